"""bf16 training against float32: the same train.run twice, once with bf16 matmul inputs, curves and scores side by side.

    python -m train.dtype_compare --data data/duckietown_sim --runs runs/bf16_compare --json results/bf16_training.json
    python -m train.dtype_compare --data data/duckietown_sim --runs runs/bf16_vit1 --blocks 1 --json F   # any setting

Runs `python -m train.run --data DATA --init INIT --preset P [settings] --out RUNS/float32` and the same with
`--compute-dtype bfloat16 --out RUNS/bfloat16` (train/steps.py: bf16 matmul inputs, float32 accumulation, float32
master weights and optimiser state), each in a child process, one after the other, with the same seed, data order
and initial weights. Writes one JSON (the run record, then per dtype the per-epoch curve of train.run's metrics.jsonl,
the test scores at the best validation epoch and the median step time per phase; then "bf16_over_f32": the step
time ratios and the test score differences) and prints a table. RUNS/float32 and RUNS/bfloat16 must not exist yet
(a run is never reused or overwritten); --json is replaced only when this command wrote it. Everything is checked
before the first run starts. Bad input: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from train import run_config
from train.run_comparison import SCORES, CompareError, head_result, train_run
from vitjax.atomic_dir import check_output
from cli.exit_codes import EXIT_REFUSED
from cli.results_json import check_json, write_json

MODULE = "train.dtype_compare"
DTYPES = ("float32", "bfloat16")
# train.run settings passed through to both runs (the rest comes from --preset and the paper's defaults)
PASSTHROUGH = ("init", "blocks", "arch", "resolution", "epochs_head", "epochs_finetune", "epoch_size", "batch_size",
               "lr_head", "lr_finetune", "seed", "workers")
CURVE = ("phase", "epoch", "train_loss", "val_loss", "val_miou", "val_macc", "step_s")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m {MODULE}", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, type=Path, help="VOC-layout dataset directory")
    p.add_argument("--runs", required=True, type=Path, help="the two runs go to RUNS/float32 and RUNS/bfloat16")
    p.add_argument("--json", required=True, type=Path, help="the comparison's JSON")
    p.add_argument("--preset", choices=sorted(run_config.PRESETS), default="cpu", help="train.run's (default cpu)")
    run_config.add_passthrough(p, PASSTHROUGH)
    return p


def run_argv(args, dtype: str) -> list[str]:
    """train.run's command line for the run in `dtype`."""
    argv = ["--data", str(args.data), "--preset", args.preset, "--out", str(args.runs / dtype)]
    if args.init is None:
        argv += ["--init", "random"]
    for key in PASSTHROUGH:
        if getattr(args, key) is not None:
            argv += [run_config.flag(key), str(getattr(args, key))]
    return argv + (["--compute-dtype", dtype] if dtype != "float32" else [])


def check_runs(args) -> dict:
    """{dtype: RunConfig} resolved as train.run will; refused when a run directory exists or lies inside an input,
    or a setting is bad (nothing is created)."""
    cfgs = {}
    for dtype in DTYPES:
        out = args.runs / dtype
        if out.exists():
            raise CompareError(f"--runs {args.runs}: {out} already exists; choose another --runs (runs are not reused)")
        check_output(out, overwrite=False, inputs=[("--data", args.data)], flag="--runs")
        cfgs[dtype] = run_config.resolve(run_config.parser("train.run's settings").parse_args(run_argv(args, dtype)))
    return cfgs


def curve(run_dir: Path) -> list[dict]:
    """Per epoch, the CURVE fields of RUN/metrics.jsonl."""
    path = run_dir / "metrics.jsonl"
    try:
        records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as e:
        raise CompareError(f"cannot read {path}: {e}") from None
    return [{k: r[k] for k in CURVE if k in r} for r in records]


def compare(report: dict) -> dict:
    """bf16 over float32: step time ratios per phase (< 1: bf16 faster) and test score differences."""
    f32, bf16 = report["float32"], report["bfloat16"]
    ratios = {}
    for phase in ("head", "finetune"):
        a, b = f32["training"].get(f"{phase}_step_s"), bf16["training"].get(f"{phase}_step_s")
        if a and b:
            ratios[f"{phase}_step_time"] = b / a
    return ratios | {f"test_{k}": bf16["test"][k] - f32["test"][k] for k in ("miou", "macc")}


def report_table(report: dict) -> str:
    lines = [f"{'dtype':<9} {'test mIoU':>9} {'test mAcc':>9} {'head step s':>11} {'finetune step s':>15} "
             f"{'final train loss':>16}"]
    for dtype in DTYPES:
        r, t = report[dtype], report[dtype]["training"]
        lines.append(f"{dtype:<9} {r['test']['miou']:>9.4f} {r['test']['macc']:>9.4f} "
                     f"{t.get('head_step_s', float('nan')):>11.4f} {t.get('finetune_step_s', float('nan')):>15.4f} "
                     f"{r['curve'][-1]['train_loss']:>16.4f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    inputs = [("--data", args.data)] + ([("--init", Path(args.init))] if args.init not in (None, "random") else [])
    try:
        check_json(args.json, MODULE, inputs)
        cfgs = check_runs(args)
        report = {"data": str(args.data), "runs": str(args.runs),
                  "settings": run_config.trained_with(cfgs["float32"])}
        for dtype in DTYPES:
            code = train_run(run_argv(args, dtype))
            if code:
                raise CompareError(f"the {dtype} run ({args.runs / dtype}) stopped with exit code {code} (its error "
                                   "is above)")
            scores = head_result(args.runs / dtype)
            report[dtype] = {"run": str(args.runs / dtype), "curve": curve(args.runs / dtype),
                             "test": {k: scores[k] for k in SCORES} | {"epoch": scores["epoch"]},
                             "training": scores["training"] or {}}
        report["bf16_over_f32"] = compare(report)
        write_json(args.json, report, MODULE, argv, inputs)
    except ValueError as e:  # CompareError, ConfigError, DatasetError
        print(f"dtype_compare: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:  # storage: an unreadable input, a full disk
        print(f"dtype_compare: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_REFUSED
    print(report_table(report))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
