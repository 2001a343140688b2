"""The quality half of the paper's Table I: mIoU / mAcc / F1 of a trained run at several input resolutions.

    python -m train.evaluate --run runs/cpu --data data/duckietown_sim --resolution 240 480 960 [--split test]
    python -m train.evaluate --run runs/cpu --data data/duckietown_sim --resolution 128 240 --compute-dtype bfloat16 \
        --json results/bf16_agreement.json        # the README's bf16 agreement

The same weights run at every resolution R (the position embedding is resized); each score is against the
split's masks downscaled to (R/8, R/8) with nearest-neighbour, over all pooled patches. Prints a table and
writes JSON (default RUN/evaluate_<split>.json) that starts with the run record (command, commit, machine, date:
cli/run_record.py). Bad input: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from train.datasets import loader as loader_lib
from train import steps
from train.datasets import voc as voc_dataset
from train.scoring import evaluate, training_time
from vitjax import backbones, segmenter, store
from cli import results_json
from cli.exit_codes import EXIT_REFUSED
from vitjax.resolution import check_resolution

MODULE = "train.evaluate"


def _inputs(args) -> list[tuple[str, Path]]:
    """What --json must never replace: the dataset, and the model the run exported (its other files, such as
    an earlier evaluate_SPLIT.json, are the run's outputs)."""
    model = args.run / "model"
    return [("--data", args.data), ("--run", model if model.is_dir() else args.run)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.evaluate", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, type=Path, help="a run directory of python -m train.run")
    parser.add_argument("--data", required=True, type=Path, help="VOC-layout dataset directory")
    parser.add_argument("--resolution", type=int, nargs="+", default=[240, 480, 960])
    parser.add_argument("--split", default="test")
    parser.add_argument("--json", type=Path, default=None, help="output JSON (default RUN/evaluate_<split>.json)")
    parser.add_argument("--workers", type=int, default=4)
    parser.add_argument("--compute-dtype", choices=("bfloat16",), default=None,
                        help="also score with bf16 matmuls and report the share of patches predicted as in float32")
    args = parser.parse_args(argv)
    try:
        for r in args.resolution:
            voc_dataset.check_resolution(r)
        model = segmenter.load(args.run)
        for r in args.resolution:  # cnn32 takes multiples of 16
            check_resolution(r, "--resolution", backbones.granularity(model.config.backbone), voc_dataset.DatasetError)
        # before the evaluation: replaced only when it is an earlier train.evaluate result, never an input
        results_json.check_json(args.json or args.run / f"evaluate_{args.split}.json", MODULE, _inputs(args))
        names = voc_dataset.read_class_names(args.data)
        if list(names) != list(model.class_names):
            raise voc_dataset.DatasetError(
                f"{args.data}/class_names.txt {names} differs from the model's classes {list(model.class_names)}"
            )
        split = voc_dataset.load_split(args.data, args.split, len(names))
    except (ValueError, store.CheckpointFormatError) as e:  # DatasetError, a bad --json path
        print(f"evaluate: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    loader = loader_lib.Loader(args.workers)
    place = steps.Placement.create(1)
    eval_step = steps.make_eval_step(model.config)
    rows = {}
    try:
        for r in args.resolution:
            if not args.compute_dtype:
                rows[r] = evaluate(model.params, model.config, split, r, loader, place, eval_step=eval_step)
                continue
            rows[r], shown = evaluate(model.params, model.config, split, r, loader, place, eval_step=eval_step,
                                      keep=len(split))
            low_scores, low_shown = evaluate(model.params, model.config, split, r, loader, place, keep=len(split),
                                             execution=model.execution.replace(compute_dtype=args.compute_dtype))
            same = sum(int((a[2] == b[2]).sum()) for a, b in zip(shown, low_shown))  # (image, truth, pred)
            rows[r][args.compute_dtype] = low_scores | {"agreement_with_float32": same / low_scores["patches"]}
    finally:
        loader.close()
    print(f"{args.split} split, {len(split)} images, trained at {model.resolution}")
    print(f"{'resolution':>10} {'patches':>9} {'mIoU':>7} {'mAcc':>7} {'F1':>7}")
    for r, s in rows.items():
        print(f"{r:>10} {s['patches']:>9} {s['miou']:>7.4f} {s['macc']:>7.4f} {s['f1']:>7.4f}")
        if args.compute_dtype:
            b = s[args.compute_dtype]
            print(f"{args.compute_dtype:>10} {b['patches']:>9} {b['miou']:>7.4f} {b['macc']:>7.4f} {b['f1']:>7.4f}"
                  f"  same class as float32 on {100 * b['agreement_with_float32']:.2f}% of patches")
        print(f"{'':>10} IoU " + ", ".join(f"{n} {v:.3f}" for n, v in zip(names, s["iou_per_class"]) if v is not None))
    out = args.json or args.run / f"evaluate_{args.split}.json"
    report = {"run": str(args.run), "data": str(args.data), "split": args.split, "train_resolution": model.resolution,
              "class_names": list(names), "training": training_time(args.run),
              "results": {str(r): s for r, s in rows.items()}}
    results_json.write_json(out, report, MODULE, argv, _inputs(args))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
