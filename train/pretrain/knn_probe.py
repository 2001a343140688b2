"""How good a frozen backbone's features are, with no training: DINO's weighted k-NN vote per patch.

    python -m train.pretrain.knn_probe --backbone runs/dino_cpu/backbone --data data/duckietown_sim --resolution 128
    python -m train.pretrain.knn_probe --backbone random --blocks 3 --data data/duckietown_sim --resolution 128 \
        --json results/knn_random.json

--backbone: a ViT backbone directory (python -m train.pretrain's RUN/backbone, python -m convert.dino_to_flax), or
`random`: DINO's initialisation with --seed, the very backbone `python -m train.run --init random --seed S
--blocks N` starts from (segmenter.init's backbone key). --blocks keeps the first N blocks (default: all of a
directory's; random: the cpu preset's). Every image of the train split and of --split (default test) is resized
to R x R as train.run's evaluation does (train/datasets/loader.py) and its mask taken to the (R/8, R/8) patch grid
(train/datasets/augment.py: each patch gets its centre pixel's label). A patch's feature is its token after the final
norm, L2-normalised, (384,); patches labelled -1 are left out. Each query patch then gets the vote of
facebookresearch/dino's eval_knn.py: its k most cosine-similar train patches, each weighing exp(sim / T) for its
class, the class with the largest sum wins (ties: the lowest class id). Scored over the pooled query patches with
vitjax/metrics.py (mIoU, mAcc, F1), as train.evaluate scores a trained head. Prints one line; --json writes the
scores after the run record (cli/run_record.py), replacing only a file this command wrote. Bad input: one line
on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from train.datasets import loader as loader_lib
from train import run as run_lib
from train import run_config
from train.datasets import voc as voc_dataset
from vitjax import backbones, metrics, preprocess, store, vit
from cli import run_record
from vitjax.atomic_dir import atomic_file, check_output
from cli.exit_codes import EXIT_REFUSED
from cli.output_path import check_writable
from vitjax.resolution import check_resolution

MODULE = "train.pretrain.knn_probe"
RANDOM = "random"
# DINO's eval_knn.py: --temperature 0.07; 20 is one of its --nb_knn (10 20 100 200) and the one it reports.
K = 20
TEMPERATURE = 0.07
QUERY_CHUNK = 1024  # query patches per similarity block: (1024, N) float32, 73 MB for 17,920 train patches
L2_EPS = 1e-12  # torch.nn.functional.normalize's eps


class ProbeError(ValueError):
    """A bad probe setting; the message is one line."""


def random_backbone(seed: int, blocks: int) -> tuple[dict, vit.ViTConfig]:
    """The backbone train.run --init random --seed seed --blocks blocks starts from: segmenter.init folds 0 into
    jax.random.key(seed) for the backbone (1 for the head)."""
    config = vit.ViTConfig(depth=blocks)
    return backbones.init(jax.random.fold_in(jax.random.key(seed), 0), config)["backbone"], config


def load_backbone(spec: str, blocks: int | None, seed: int) -> tuple[dict, vit.ViTConfig, dict]:
    """(ViT params, config, {"backbone", "depth", ...} description) of --backbone DIR|random; --blocks keeps the
    first blocks (train.run's truncation). ProbeError / store.CheckpointFormatError / ConfigError otherwise."""
    if blocks is not None and not 1 <= blocks <= 12:
        raise ProbeError(f"--blocks must be 1..12, got {blocks}")
    if spec == RANDOM:
        depth = blocks or run_config.PRESETS["cpu"]["blocks"]
        params, config = random_backbone(seed, depth)
        return params, config, {"backbone": RANDOM, "seed": seed, "depth": depth}
    path = Path(spec)
    if not path.is_dir():
        raise ProbeError(f"--backbone {path}: no such directory (a ViT backbone directory, or random)")
    params, config = vit.load(path)
    entries, config = run_lib.truncate({"backbone": params}, config, blocks)
    return entries["backbone"], config, {"backbone": str(path), "depth": config.depth,
                                         "source": store.read_record(path, store.BACKBONE).get("source")}


@functools.partial(jax.jit, static_argnums=2)
def patch_features(params, images, config: vit.ViTConfig):
    """uint8 (B, R, R, 3) RGB -> (B, R/8, R/8, 384) patch tokens after the final norm, each of unit L2 norm."""
    feats = vit.patch_features(params, preprocess.normalize_uint8(images), config)  # (B, R/8, R/8, 384)
    return feats / jnp.maximum(jnp.linalg.norm(feats, axis=-1, keepdims=True), L2_EPS)


def split_features(params, config, split, resolution: int, loader, batch_size: int = 8):
    """(features (P, 384) float32, labels (P,) int32) of every labelled patch of `split` at `resolution`: images
    in file order, patches row-major, -1 patches dropped (the loader's eval batches: resize + augment.targets)."""
    feats, labels = [], []
    for images, targets in loader.eval_batches(split, resolution, batch_size):  # (B, R, R, 3), (B, R/8, R/8)
        f = np.asarray(patch_features(params, images, config))
        keep = targets != metrics.IGNORE
        feats.append(f[keep])
        labels.append(targets[keep])
    return np.concatenate(feats), np.concatenate(labels).astype(np.int32)


@functools.partial(jax.jit, static_argnames=("num_classes", "k"))
def _votes(train_feats, train_labels, queries, temperature, *, num_classes: int, k: int):
    """(Q, D) unit queries against (N, D) unit train features -> (Q, C) summed exp(sim / T) of the k nearest."""
    sim = jnp.matmul(queries, train_feats.T, precision=jax.lax.Precision.HIGHEST)  # (Q, N) cosine
    top, index = jax.lax.top_k(sim, k)  # (Q, k) each, most similar first
    onehot = jax.nn.one_hot(train_labels[index], num_classes, dtype=sim.dtype)  # (Q, k, C)
    return jnp.einsum("qk,qkc->qc", jnp.exp(top / temperature), onehot)


def knn_votes(train_feats, train_labels, queries, num_classes: int, k: int = K, temperature: float = TEMPERATURE,
              chunk: int = QUERY_CHUNK) -> np.ndarray:
    """DINO's weighted k-NN class votes, (Q, C) float32: for each query the k train rows of largest dot product
    (cosine, for unit rows), each adding exp(sim / temperature) to its label's entry. Computed `chunk` queries
    at a time (memory chunk x N); the last chunk is zero-padded so every block has one shape (one compile)."""
    train_feats, queries = np.asarray(train_feats, np.float32), np.asarray(queries, np.float32)
    train_labels = np.asarray(train_labels, np.int32)
    if not 1 <= k <= len(train_feats):
        raise ProbeError(f"--k must be 1..{len(train_feats)} (the train patches), got {k}")
    if not temperature > 0:
        raise ProbeError(f"--temperature must be > 0, got {temperature}")
    chunk = max(1, min(chunk, len(queries)))
    train_j, labels_j = jnp.asarray(train_feats), jnp.asarray(train_labels)
    out = []
    for start in range(0, len(queries), chunk):
        block = queries[start : start + chunk]
        padded = np.zeros((chunk, queries.shape[1]), np.float32)
        padded[: len(block)] = block
        votes = _votes(train_j, labels_j, jnp.asarray(padded), np.float32(temperature), num_classes=num_classes, k=k)
        out.append(np.asarray(votes)[: len(block)])
    return np.concatenate(out) if out else np.zeros((0, num_classes), np.float32)


def knn_predict(train_feats, train_labels, queries, num_classes: int, k: int = K,
                temperature: float = TEMPERATURE, chunk: int = QUERY_CHUNK) -> np.ndarray:
    """(Q,) int32 winning class of each query (argmax of `knn_votes`: ties go to the lowest class id)."""
    votes = knn_votes(train_feats, train_labels, queries, num_classes, k, temperature, chunk)
    return np.argmax(votes, axis=1).astype(np.int32)


def probe(params, config, train, query, resolution: int, num_classes: int, loader, *, k: int = K,
          temperature: float = TEMPERATURE, batch_size: int = 8) -> dict:
    """Scores of the k-NN classifier on `query`'s labelled patches with `train`'s as the reference set:
    {"miou", "macc", "f1", "acc", "patches", "train_patches", "iou_per_class", "seconds"}."""
    t0 = time.perf_counter()
    train_feats, train_labels = split_features(params, config, train, resolution, loader, batch_size)
    query_feats, query_labels = split_features(params, config, query, resolution, loader, batch_size)
    if not len(train_labels):
        raise ProbeError(f"split {train.name!r} has no labelled patch at resolution {resolution}: no reference set")
    if not len(query_labels):
        raise ProbeError(f"split {query.name!r} has no labelled patch at resolution {resolution}: nothing to score")
    pred = knn_predict(train_feats, train_labels, query_feats, num_classes, k, temperature)
    cm = metrics.confusion_matrix(query_labels, pred, num_classes)
    iou = [None if v != v else v for v in metrics.per_class(cm)["iou"]]  # NaN (absent class) -> None: valid JSON
    return metrics.scores(cm) | {"patches": int(cm.sum()), "train_patches": int(len(train_labels)),
                                 "iou_per_class": iou, "seconds": round(time.perf_counter() - t0, 2)}


def result_owner(module: str):
    """An atomic_file owner: an existing JSON may be replaced only when `python -m module` wrote it."""
    def owner(path: Path) -> str | None:
        try:
            command = json.loads(path.read_text()).get("command", "")
        except (OSError, ValueError, AttributeError):
            command = None
        if isinstance(command, str) and (command + " ").startswith(f"python -m {module} "):
            return None
        return f"is not a result written by python -m {module}"
    return owner


def check_json(path, module: str, inputs) -> Path:
    """--json is writable and, if it exists, ours to replace (nothing is created): before the work starts."""
    check_writable(path, "--json")
    return check_output(path, overwrite=True, owner=result_owner(module), inputs=inputs, flag="--json")


def write_json(path, report: dict, module: str, argv, inputs) -> None:
    """run_record.write's JSON, through a temporary sibling renamed over `path` (a reader never sees half)."""
    with atomic_file(path, overwrite=True, owner=result_owner(module), inputs=inputs, flag="--json") as tmp:
        run_record.write(tmp, report, module, argv)


def load_data(data, split: str):
    """(class names, train split, query split); DatasetError for bad data, ProbeError for --split train."""
    if split == "train":
        raise ProbeError("--split train: the train split is the k-NN's reference set; score val or test")
    names = voc_dataset.read_class_names(data)
    return names, voc_dataset.load_split(data, "train", len(names)), voc_dataset.load_split(data, split, len(names))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m {MODULE}", description=__doc__.split("\n")[0])
    parser.add_argument("--backbone", required=True, help="a ViT backbone directory, or random")
    parser.add_argument("--data", required=True, type=Path, help="VOC-layout dataset directory")
    parser.add_argument("--resolution", required=True, type=int, help="square input side, a multiple of 8")
    parser.add_argument("--blocks", type=int, default=None, help="keep the first N blocks (random: default "
                        f"{run_config.PRESETS['cpu']['blocks']}, the cpu preset's)")
    parser.add_argument("--k", type=int, default=K, help=f"neighbours voting (default {K})")
    parser.add_argument("--temperature", type=float, default=TEMPERATURE, help=f"default {TEMPERATURE}")
    parser.add_argument("--seed", type=int, default=0, help="the random backbone's (train.run's --seed)")
    parser.add_argument("--split", default="test", help="the split scored (default test)")
    parser.add_argument("--batch-size", type=int, default=8, help="images per feature forward")
    parser.add_argument("--workers", type=int, default=2, help="host threads resizing images")
    parser.add_argument("--json", type=Path, default=None, help="write the scores here")
    args = parser.parse_args(argv)
    inputs = [("--data", args.data)] + ([] if args.backbone == RANDOM else [("--backbone", args.backbone)])
    try:
        check_resolution(args.resolution, "--resolution")
        if args.batch_size < 1:
            raise ProbeError(f"--batch-size must be >= 1, got {args.batch_size}")
        if args.json is not None:
            check_json(args.json, MODULE, inputs)
        params, config, described = load_backbone(args.backbone, args.blocks, args.seed)
        names, train, query = load_data(args.data, args.split)
        loader = loader_lib.Loader(args.workers)
        try:
            result = probe(params, config, train, query, args.resolution, len(names), loader, k=args.k,
                           temperature=args.temperature, batch_size=args.batch_size)
        finally:
            loader.close()
        report = {**described, "data": str(args.data), "split": args.split, "resolution": args.resolution,
                  "k": args.k, "temperature": args.temperature, "class_names": list(names), "results": result}
        if args.json is not None:
            write_json(args.json, report, MODULE, argv, inputs)
    except (ValueError, store.CheckpointFormatError) as e:  # ProbeError, DatasetError, ConfigError, OutputRefused
        print(f"knn_probe: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:  # storage: an unreadable input, a full disk
        print(f"knn_probe: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"k-NN (k {args.k}, T {args.temperature}) on {backbones.name(config)} {described['backbone']} at "
          f"{args.resolution}: {args.split} {result['patches']} patches vs train {result['train_patches']}: "
          f"mIoU {result['miou']:.4f} mAcc {result['macc']:.4f} F1 {result['f1']:.4f}"
          + (f"; wrote {args.json}" if args.json is not None else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
