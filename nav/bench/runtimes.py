"""nav.run's ONNX runtimes against the same runtime in the benchmark's own pipeline (what a deployer would write).

    python -m nav.bench.runtimes --depths 1 --resolutions 240 480 --reps 5 --json results/runtimes.json

For each runtime (ONNX Runtime, OpenVINO in f32 and in its default precision) two worker processes are timed in
paired rounds (nav/bench/pipelines.py's measure_row): the peer (nav/bench/peers.py: cv2 resize, numpy normalise,
the exported reference network, the numpy controller) and `nav.run --runtime` (nav/robot/onnx_policy.py:
vitjax's jitted resize and normalisation, the same graph exported by convert.flax_to_onnx, vitjax's controller),
both from a raw 480x640 camera frame to (v, omega). Reported per row: each pipeline's images/s and the paired
ratio navrun / peer of images/s (1.0: as fast; the issue's target is >= 0.95), its min-max over rounds. Writes the
JSON the README's "runtimes" sentence is rendered from (results/render.py). Bad input: one line, exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cli import results_json
from cli.exit_codes import EXIT_REFUSED
from nav.bench.peers import missing_package
from nav.bench.pipelines import NAVRUN, measure_row
from vitjax.resolution import resolution_error


def row(depth: int, r: int, reps: int) -> dict:
    frameworks = [fw for pair in NAVRUN.items() for fw in pair[::-1]]  # peer, then nav.run's, per runtime
    times = measure_row(depth, r, reps, frameworks)
    out = {"depth": depth, "resolution": r}
    for navrun, peer in NAVRUN.items():
        if "error" in times[navrun] or "error" in times[peer]:
            out[peer] = {"error": times[navrun].get("error") or times[peer].get("error")}
            continue
        pairs = [p / n for n, p in zip(times[navrun]["times_s"], times[peer]["times_s"])]  # navrun's speed / peer's
        out[peer] = {"peer_images_per_s": round(times[peer]["images_per_s"], 3),
                     "navrun_images_per_s": round(times[navrun]["images_per_s"], 3),
                     "ratio": round(float(np.median(pairs)), 3), "ratio_range": [round(min(pairs), 3),
                                                                                  round(max(pairs), 3)],
                     "precision": times[navrun].get("openvino_precision", "f32")}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nav.bench.runtimes", description=__doc__.split("\n")[0])
    parser.add_argument("--depths", type=int, nargs="+", default=[1])
    parser.add_argument("--resolutions", type=int, nargs="+", default=[240, 480])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    errors = [resolution_error(r, "--resolutions") for r in args.resolutions]
    errors += [f"--depths must be 1..12, got {d}" for d in args.depths if not 1 <= d <= 12]
    errors += [f"--reps must be >= 1, got {args.reps}"] if args.reps < 1 else []
    errors += [f"needs {m}: pip install -e '.[bench]'" for m in {missing_package(p) for p in NAVRUN.values()} if m]
    if args.json:
        try:
            results_json.check_json(args.json, "nav.bench.runtimes", ())
        except ValueError as e:
            errors.append(str(e))
    if error := next((e for e in errors if e), None):
        print(f"nav.bench.runtimes: error: {error}", file=sys.stderr)
        return EXIT_REFUSED
    rows = []
    for depth in args.depths:
        for r in args.resolutions:
            rows.append(row(depth, r, args.reps))
            for peer in NAVRUN.values():
                cell = rows[-1][peer]
                print(f"ViT-{depth} {r}: {peer:13s} " + (f"error: {cell['error']}" if "error" in cell else
                      f"peer {cell['peer_images_per_s']:.2f} im/s, nav.run {cell['navrun_images_per_s']:.2f} im/s, "
                      f"ratio {cell['ratio']:.3f} ({cell['ratio_range'][0]:.3f}-{cell['ratio_range'][1]:.3f})"),
                      flush=True)
    if args.json:
        results_json.write_json(args.json, {"reps": args.reps, "rows": rows}, "nav.bench.runtimes", argv)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
