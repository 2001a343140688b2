"""The paper's Table I on this machine: vitjax next to the PyTorch pipeline the authors ran.

    python -m nav.bench --json runs/bench.json                   # ViT 1 and 3 blocks at 240, 480, 960
    python -m nav.bench --reps 7 --bf16 --resolutions 240 480 --json results/bench.json    # the README's Table I
    python -m nav.bench --depths 1 --resolutions 64 --reps 2 --json runs/bench_tiny.json    # CI's tiny mode
    python -m nav.bench --peers --bf16 --ffi --auto --reps 5 --resolutions 240 480 --json results/bench.json  # + deployment peers
    python -m nav.bench --depths 1 3 --cnns cnn24 cnn32 --bf16 --ffi --auto --reps 5 --resolutions 240 480 --json results/table_i.json
    python -m nav.bench --depths 1 3 --cnns cnn24 cnn32 --bf16 --ffi --reps 2 --resolutions 960 --json results/table_i_960.json

Each row runs one worker process per pipeline (vitjax f32, vitjax bf16 with --bf16, PyTorch; same thread
count, random weights of the same network: a ViT cut or, with --cnns, a ResNet-50 cut (nav/bench/models.py),
with the MLP head), so peak RSS is the pipeline's own. Timed: the whole
per-frame pipeline from a raw 480x640 uint8 camera frame to (v, omega):
- vitjax: `vitjax.nav.step` (resize, normalise, ViT, head, argmax, controller in one compiled call);
- PyTorch: cv2.resize + numpy normalise + the reference network forward (convert/torch_reference.py, DINO's
  architecture) + nn.Sequential head + argmax + the controller in numpy (as the authors' agent did).
With --peers (`pip install -e '.[bench]'`): torch.compile, ONNX Runtime and OpenVINO (f32 and default precision)
run the same reference network inside the same per-frame pipeline (nav/bench/peers.py), paired with vitjax in
rounds of their own (vitjax's `peer_rounds` in the JSON).
Timing is paired: each of `--reps` rounds runs a burst of frames (~0.3 s; its mean is the round's time) in
every worker back to back (the others wait idle), then a 2048^2 f32 matmul in each, so a shared or throttled
machine slows both sides of a pair alike. Reported: median and spread of the round times, the median of the
per-round vitjax/PyTorch ratios, compile time, achieved GFLOP/s (analytic FLOPs) and its median share of the
same round's matmul GFLOP/s (bf16: also of a 2048^2 bf16 matmul with f32 accumulation), and each vitjax row's
paired ratio to every other pipeline.
PyTorch's ViT at 960 needs ~21 GB for dense attention; it is skipped unless --torch-960 (the CNNs always run).
The JSON starts with the run record (command, commit, machine, date: cli/run_record.py); results/render.py
turns results/table_i.json and results/table_i_960.json into the README's Table I. The pipelines, the workers
and the paired timing are nav/bench/pipelines.py; this module is the command line and the report.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nav.bench import models as bench_models
from nav.bench.models import model_flops
from nav.bench.peers import PEERS
from nav.bench.pipelines import VITJAX, measure_row, serve
from cli.one_line_parser import OneLineParser
from cli import results_json
from cli.exit_codes import EXIT_REFUSED
from vitjax import resnet
from vitjax.resolution import resolution_error

# Rough peak of the PyTorch reference at 960 (not measured): its dense (6, 14401, 14401) f32 attention is ~5 GB
# per matrix, and about four are alive at once (scores, scaled scores, softmax, the previous block's attention).
TORCH_960_GB = 21
# The printed table: (header, width, the row's pipeline, its key, format); "-" where a pipeline has no value.
COLUMNS = (("vitjax im/s", 11, "vitjax", "images_per_s", ".2f"), ("torch im/s", 10, "torch", "images_per_s", ".2f"),
           ("ratio", 5, "vitjax", "ratio", ".2f"), ("bf16 im/s", 9, "vitjax-bf16", "images_per_s", ".2f"),
           ("ratio", 5, "vitjax-bf16", "ratio", ".2f"), ("ffi im/s", 8, "vitjax-ffi", "images_per_s", ".2f"),
           ("ratio", 5, "vitjax-ffi", "ratio", ".2f"), ("auto im/s", 9, "vitjax-auto", "images_per_s", ".2f"),
           ("jax MB", 6, "vitjax", "peak_rss_mb", ".0f"),
           ("torch MB", 8, "torch", "peak_rss_mb", ".0f"), ("GFLOP/s", 7, "vitjax", "gflops", ".1f"),
           ("matmul", 6, "vitjax", "matmul_gflops", ".1f"), ("share", 5, "vitjax", "share_of_matmul", ".0%"))


def parse_args(argv):
    parser = OneLineParser("bench", prog="python -m nav.bench", description=__doc__.split("\n")[0])
    parser.add_argument("--depths", type=int, nargs="*", default=[1, 3], help="ViT rows (none: --depths alone)")
    parser.add_argument("--cnns", nargs="*", choices=resnet.ARCHS, default=[],
                        help="also the paper's CNN rows: the DINO ResNet-50 cuts (cnn24, cnn32)")
    parser.add_argument("--resolutions", type=int, nargs="+", default=[240, 480, 960])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--no-torch", action="store_true", help="vitjax rows only")
    parser.add_argument("--torch-960", action="store_true", help="also run PyTorch at 960 (~21 GB)")
    parser.add_argument("--bf16", action="store_true", help="also time vitjax with bf16 matmuls (f32 accumulation)")
    parser.add_argument("--ffi", action="store_true", help="also time vitjax f32 with the fused C++ attention kernel")
    parser.add_argument("--auto", action="store_true",
                        help="also time what --compute-dtype/--attention auto picks here (vitjax/fastest.py)")
    parser.add_argument("--peers", action="store_true",
                        help="also time torch.compile, ONNX Runtime and OpenVINO (pip install -e '.[bench]')")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--worker", nargs=3, metavar=("FRAMEWORK", "DEPTH", "R"), help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def first_error(args) -> str | None:
    """The first bad value, in one line (the old combined line did not say which flag was wrong)."""
    errors = [resolution_error(r, "--resolutions") for r in args.resolutions]
    if "cnn32" in args.cnns:  # its layer3 runs at stride 16
        errors += [resolution_error(r, "--resolutions (with cnn32)", 16) for r in args.resolutions]
    errors += [f"--depths must be 1..12, got {d}" for d in args.depths if not 1 <= d <= 12]
    errors += [f"--reps must be >= 1, got {args.reps}"] if args.reps < 1 else []
    if args.json:  # before minutes of timing, not after
        errors.append(results_json.json_error(args.json, "nav.bench"))
    return next((e for e in errors if e), None)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.worker:
        framework, model, r = args.worker
        return serve(framework, bench_models.parse(model), int(r))
    if error := first_error(args):
        print(f"bench: error: {error}", file=sys.stderr)
        return EXIT_REFUSED
    print(header())
    rows = []
    for model in [*args.depths, *args.cnns]:
        for r in args.resolutions:
            rows.append(measure(model, r, args))
            report(rows[-1])
    if args.json:
        results_json.write_json(args.json, {"reps": args.reps, "rows": rows}, "nav.bench", argv)
        print(f"wrote {args.json}")
    return 0


def measure(model, r: int, args) -> dict:
    """One Table I row: vitjax (and bf16) paired with eager PyTorch, then, with --peers, with the peers."""
    vit = bench_models.is_vit(model)  # the attention kernel has nothing to do in a CNN
    frameworks = ["vitjax"] + [fw for fw, on in (("vitjax-bf16", args.bf16), ("vitjax-ffi", args.ffi and vit),
                                                  ("vitjax-auto", args.auto)) if on]
    torch_runs = not args.no_torch and (r < 960 or args.torch_960 or not bench_models.is_vit(model))
    frameworks += ["torch"] if torch_runs else []
    key = {"depth": model} if bench_models.is_vit(model) else {"arch": model}
    row = {"model": bench_models.label(model), **key, "resolution": r, "output": r // 8,
           "patches": (r // 8) ** 2, "gflop_per_frame": model_flops(model, r) / 1e9}
    row |= measure_row(model, r, args.reps, frameworks)
    if torch_runs and args.peers:
        add_peer_rounds(row, model, r, args.reps, [fw for fw in frameworks if fw in VITJAX])
    if not args.no_torch and not torch_runs:
        row["torch"] = {"skipped": "dense attention; --torch-960 runs it", "estimated_peak_gb": TORCH_960_GB}
    if "ratio" in row["vitjax"]:
        row["ratio"] = row["vitjax"]["ratio"]
    return row


def add_peer_rounds(row: dict, model, r: int, reps: int, vit_fws: list[str]) -> None:
    """The peers are paired with vitjax in rounds of their own: with all seven pipelines in one round, eager
    PyTorch at 480 ran at half its speed (1.06 against 2.35 im/s with vitjax alone or with the peers alone), a
    disturbance between processes this benchmark cannot remove."""
    second = measure_row(model, r, reps, vit_fws + list(PEERS))
    for fw in vit_fws:
        keep = ("images_per_s", "median_s", "times_s", "ratios")
        row[fw]["peer_rounds"] = {k: second[fw][k] for k in keep if k in second[fw]}
        row[fw].setdefault("ratios", {}).update(second[fw].get("ratios", {}))
    row |= {p: second[p] for p in PEERS}


def header() -> str:
    return (f"{'model':12s} {'R':>4s} {'patches':>7s} {'params':>10s} "
            + " ".join(f"{name:>{width}s}" for name, width, *_ in COLUMNS))


def report(row: dict) -> None:
    """The row's line of the table, then a line per failed pipeline and per peer (its ratios to vitjax)."""
    def cell(fw, key, spec):
        values = row.get(fw, {})
        return format(values[key], spec) if key in values else "-"

    print(f"{row['model']:12s} {row['resolution']:4d} {row['patches']:7d} {cell('vitjax', 'params', ',d'):>10s} "
          + " ".join(f"{cell(fw, key, spec):>{width}s}" for _, width, fw, key, spec in COLUMNS), flush=True)
    for fw in (*VITJAX, "torch", *PEERS):
        if "error" in row.get(fw, {}):
            print(f"  {fw}: {row[fw]['error']}", flush=True)
        elif fw in PEERS and fw in row:
            vs = "  ".join(f"{v}/{fw} {row[v]['ratios'][fw]['median']:.2f}" for v in VITJAX
                           if fw in row.get(v, {}).get("ratios", {}))
            print(f"  {fw:13s} {row[fw]['images_per_s']:8.2f} im/s  {vs}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
