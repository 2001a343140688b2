"""Training throughput per device with several processes against one process on as many devices (CPU, loopback).

    python -m train.bench_processes --json results/multiprocess.json

Runs train.pretrain's tiny loopback configuration (a 1-block ViT-S/8, 32 px global and 16 px local crops, a
total batch of 8) twice on 4 simulated CPU devices: 1 process x 4 devices, then 2 processes x 2 devices over gloo
(train/local_cluster.py). A run's step time is the median `step_s` of its epochs after the first (the first
compiles); steps/s per device = 1 / (step_s x devices). Writes the JSON the README's "multiprocess" block is
rendered from (results/render.py), with cli/run_record.py's command, commit and machine (CPU and its ISA). Both
configurations share the machine's cores: the ratio says what the second process and gloo cost, not what a
second host would add. Bad input: one line on stderr, exit 2.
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

FRAMES = local_cluster.ROOT / "data" / "duckietown_sim" / "train" / "JPEGImages"
DEVICES = 4
TINY = ["--init", "random", "--preset", "cpu", "--blocks", "1", "--global-size", "32", "--local-size", "16",
        "--local-crops-number", "2", "--batch-size", "8", "--out-dim", "128", "--head-hidden", "64",
        "--bottleneck", "32", "--workers", "1", "--warmup-epochs", "0"]


def measure(processes: int, epochs: int, epoch_size: int, out: Path) -> dict:
    """{"processes", "devices_per_process", "step_s", "steps_per_s_per_device"} of one run."""
    args = ["--frames", FRAMES, "--out", out, *TINY, "--epochs", epochs, "--epoch-size", epoch_size]
    done = local_cluster.finish(local_cluster.launch("train.pretrain", args, processes, DEVICES // processes))
    for code, _, err in done:
        if code != 0:
            raise RuntimeError(f"train.pretrain with {processes} processes failed: "
                               f"{(err.strip().splitlines() or ['?'])[-1]}")
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    step_s = statistics.median(r["step_s"] for r in records[1:])
    return {"processes": processes, "devices_per_process": DEVICES // processes, "step_s": round(step_s, 4),
            "steps_per_s_per_device": round(1 / (step_s * DEVICES), 3)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.bench_processes", description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, required=True, help="where to write the results")
    parser.add_argument("--epochs", type=int, default=4, help="epochs per run (the first is not timed)")
    parser.add_argument("--epoch-size", type=int, default=48, help="frames per epoch (6 steps of 8)")
    args = parser.parse_args(argv)
    if args.epochs < 2 or args.epoch_size < 8:
        print("train.bench_processes: error: --epochs must be >= 2 and --epoch-size >= 8", file=sys.stderr)
        return EXIT_REFUSED
    if not args.json.parent.is_dir():
        print(f"train.bench_processes: error: {args.json.parent} is not a directory", file=sys.stderr)
        return EXIT_REFUSED
    with tempfile.TemporaryDirectory() as tmp:
        try:
            rows = [measure(p, args.epochs, args.epoch_size, Path(tmp) / f"p{p}") for p in (1, 2)]
        except RuntimeError as e:
            print(f"train.bench_processes: error: {e}", file=sys.stderr)
            return EXIT_REFUSED
    ratio = rows[1]["steps_per_s_per_device"] / rows[0]["steps_per_s_per_device"]
    data = {"devices": DEVICES, "batch_size": 8, "config": "train.pretrain " + " ".join(TINY), "rows": rows,
            "ratio": round(ratio, 3)}
    run_record.write(args.json, data, "train.bench_processes", argv)
    print(f"steps/s per device: 1 x {DEVICES} {rows[0]['steps_per_s_per_device']}, 2 x {DEVICES // 2} "
          f"{rows[1]['steps_per_s_per_device']} (ratio {ratio:.2f}); wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
