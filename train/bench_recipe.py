"""Pretraining throughput of a train.pretrain preset per device, on the machine at hand.

    python -m train.bench_recipe --preset dino-vits8 --json results/pretrain_recipe.json

Runs `train.pretrain --preset PRESET` as one process on one device (on a CPU: every core as one device) for
--epochs epochs of --epoch-size frames at a per-device batch of --batch-size images, in place of the preset's own
total batch (1024 for dino-vits8, which is spread over a pod's devices: what one device computes per image is the
same). Everything else is the preset's: model, crops, head. Throughput is the median `images_per_s` of the epochs
after the first (the first compiles). Writes the JSON the README's "pretrain-recipe" sentence is rendered from
(results/render.py), with cli/run_record.py's command, commit and machine (CPU and its ISA). Bad input: one line
on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

from cli import run_record
from cli.exit_codes import EXIT_REFUSED
from train import local_cluster
from train.pretrain.config import PRESETS

FRAMES = local_cluster.ROOT / "data" / "duckietown_sim" / "train" / "JPEGImages"


def measure(preset: str, batch_size: int, epochs: int, epoch_size: int, out: Path) -> dict:
    """{"step_s", "images_per_s", "epochs_timed"} of one run of the preset on one device."""
    args = ["--frames", FRAMES, "--out", out, "--init", "random", "--preset", preset, "--batch-size", batch_size,
            "--epochs", epochs, "--epoch-size", epoch_size, "--workers", 1, "--warmup-epochs", 0,
            "--warmup-teacher-temp-epochs", 0]  # the schedules shape no step's cost
    (code, _, err), = local_cluster.finish(local_cluster.launch("train.pretrain", args, 1, 1), timeout=3600)
    if code != 0:
        raise RuntimeError(f"train.pretrain --preset {preset} failed: {(err.strip().splitlines() or ['?'])[-1]}")
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()][1:]
    return {"step_s": round(statistics.median(r["step_s"] for r in records), 3),
            "images_per_s": round(statistics.median(r["images_per_s"] for r in records), 3),
            "epochs_timed": len(records)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.bench_recipe", description=__doc__.split("\n")[0])
    parser.add_argument("--preset", required=True, choices=sorted(PRESETS), help="train.pretrain's --preset")
    parser.add_argument("--json", type=Path, required=True, help="where to write the results")
    parser.add_argument("--batch-size", type=int, default=2, help="images per step on the one device")
    parser.add_argument("--epochs", type=int, default=3, help="epochs (the first is not timed)")
    parser.add_argument("--epoch-size", type=int, default=4, help="frames per epoch")
    args = parser.parse_args(argv)
    if args.epochs < 2 or args.batch_size < 1 or args.epoch_size < args.batch_size:
        print("train.bench_recipe: error: --epochs must be >= 2, --batch-size >= 1 and --epoch-size >= --batch-size",
              file=sys.stderr)
        return EXIT_REFUSED
    if not args.json.parent.is_dir():
        print(f"train.bench_recipe: error: {args.json.parent} is not a directory", file=sys.stderr)
        return EXIT_REFUSED
    with tempfile.TemporaryDirectory() as tmp:
        try:
            row = measure(args.preset, args.batch_size, args.epochs, args.epoch_size, Path(tmp) / "run")
        except RuntimeError as e:
            print(f"train.bench_recipe: error: {e}", file=sys.stderr)
            return EXIT_REFUSED
    preset = PRESETS[args.preset]
    data = {"preset": args.preset, "preset_batch_size": preset.get("batch_size"), "epochs": preset.get("epochs"),
            "devices": 1, "batch_size": args.batch_size, "epoch_size": args.epoch_size, **row}
    run_record.write(args.json, data, "train.bench_recipe", argv)
    print(f"--preset {args.preset}: {row['images_per_s']} images/s on one device ({row['step_s']} s a step of "
          f"{args.batch_size}); wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
