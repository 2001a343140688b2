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
vitjax/metrics.py (mIoU, mAcc, F1), as train.evaluate scores a trained head (the classifier:
train/pretrain/knn.py). Prints one line; --json writes the
scores after the run record (cli/run_record.py), replacing only a file this command wrote. Bad input: one line
on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from train.datasets import loader as loader_lib
from train import run_config
from train.pretrain.knn import K, RANDOM, TEMPERATURE, ProbeError, load_backbone, load_data, probe
from vitjax import backbones, store
from cli.exit_codes import EXIT_REFUSED
from cli.results_json import check_json, write_json
from vitjax.resolution import check_resolution

MODULE = "train.pretrain.knn_probe"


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
