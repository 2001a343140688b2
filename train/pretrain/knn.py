"""DINO's weighted k-NN vote per patch on a frozen backbone's features: how good they are, with no training.

The classifier behind `python -m train.pretrain.knn_probe` (its docstring says what is scored and how) and
train.pretrain.ssl_compare: the backbone (a directory, or the random one train.run starts from), its unit patch
features, the vote of facebookresearch/dino's eval_knn.py, and the scores over the pooled query patches.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from train import run_config
from train.datasets import voc as voc_dataset
from vitjax import backbones, metrics, preprocess, store, vit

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
    first blocks (backbones.truncate, as train.run cuts). ProbeError / store.CheckpointFormatError / ConfigError
    otherwise."""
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
    entries, config = backbones.truncate({"backbone": params}, config, blocks, run_config.ConfigError)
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


def load_data(data, split: str):
    """(class names, train split, query split); DatasetError for bad data, ProbeError for --split train."""
    if split == "train":
        raise ProbeError("--split train: the train split is the k-NN's reference set; score val or test")
    names = voc_dataset.read_class_names(data)
    return names, voc_dataset.load_split(data, "train", len(names)), voc_dataset.load_split(data, split, len(names))
