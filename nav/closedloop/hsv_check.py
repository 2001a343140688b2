"""The HSV baseline's line detection (nav/closedloop/hsv_baseline.py) measured against the simulator's labels.

    python -m nav.closedloop.hsv_check --check [--ranges dt-core|sim] [--resolution 480] [--poses 12]
    result = check("dt-core", resolution=240, poses=4, sim=sim)   # {class: {pixel_recall, ..., patch_precision}}

Pixel and patch recall / precision of the white and yellow lines on vitjax_loop frames (12 lane poses at 320x240
by default), the simulator's own labels as the truth: the measurement hsv_baseline's docstring quotes.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from nav.closedloop import hsv_baseline as hsv
from vitjax.classes import CLASS_ID
from vitjax.resolution import resolution_error


def check(ranges: str, resolution: int, poses: int, sim=None) -> dict:
    """Detection quality on simulator frames of vitjax_loop (or of `sim`, an open SimClient): pixel and
    patch recall / precision against the simulator's labels."""
    from sim.client import SimClient

    own = sim is None
    if own:
        sim = SimClient("vitjax_loop", 320, 240)
    tallies = {name: np.zeros(6) for name in ("yellow-lane", "white-lane")}
    try:
        sim.reset(seed=0)
        for seed in range(poses):
            frame, _ = sim.sample_pose(seed, 0.03, 0.2)
            labels = sim.labels()
            masks, cmap = hsv.pixel_masks(frame, ranges), hsv.class_map(frame, resolution, ranges)
            truth = hsv.patch_labels(labels, resolution)
            for name, t in tallies.items():
                cid = CLASS_ID[name]
                t += [(labels == cid).sum(), (masks[name] & (labels == cid)).sum(), masks[name].sum(),
                      (truth == cid).sum(), ((cmap == cid) & (truth == cid)).sum(), (cmap == cid).sum()]
    finally:
        if own:
            sim.close()
    return {name: {"pixel_recall": t[1] / max(t[0], 1), "pixel_precision": t[1] / max(t[2], 1),
                   "patch_recall": t[4] / max(t[3], 1), "patch_precision": t[4] / max(t[5], 1)}
            for name, t in tallies.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nav.closedloop.hsv_check", description=__doc__.split("\n")[0])
    p.add_argument("--check", action="store_true", help="measure detection against simulator labels")
    p.add_argument("--ranges", default="dt-core", choices=sorted(hsv.RANGES))
    p.add_argument("--resolution", type=int, default=480)
    p.add_argument("--poses", type=int, default=12)
    args = p.parse_args(argv)
    if not args.check:
        p.error("nothing to do: pass --check")
    # One message per flag, naming the value (the old combined line named neither).
    if bad := resolution_error(args.resolution, "--resolution"):
        p.error(bad)
    if args.poses < 1:
        p.error(f"--poses must be >= 1, got {args.poses}")
    from sim.client import SimError

    try:
        result = check(args.ranges, args.resolution, args.poses)
    except SimError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for name, r in result.items():
        print(f"{args.ranges:8s} {name:12s} " + "  ".join(f"{k} {v:.3f}" for k, v in r.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
