"""Frames and per-pixel labels from the Duckietown simulator, for `python -m train.make_dataset sim`.

Frame i goes to map `maps[i % len(maps)]` and is rendered at a pose drawn with seed (seed, i): a point along
the right lane of a random road tile (the simulator's lane curve), offset from it and turned from the lane
direction, by `--poses`: `drift` (default) makes half the frames "on course" (up to 5 cm, 0.25 rad) and half
"drifting" (up to 16 cm, wheels on or over a line, and 0.7 rad): a driver sees its own mistakes and must still
segment them, or it cannot recover. `lane` (up to 8 cm, 0.35 rad, the bundled set's spread) stays near the lane. `hard`
poses half the frames of a map with road objects before a duckie or duckiebot, on either lane, part way into the
other lane and turned (the states of a pass), the other half as `drift`. `--dress-objects` draws every object at a
random size and colour per frame (render and labels alike). On maps with objects,
8 such poses are tried and the one that sees the most object pixels is kept, so obstacles are in view. With domain
randomisation on, the simulator also varies lighting, textures and camera pose per episode. Labels come
from the simulator's scene (sim/labelpass.py), not from colours.
"""

from __future__ import annotations

import sys

import numpy as np
from tqdm import tqdm

from sim.client import SimClient
from train.datasets import voc_writer
from vitjax.classes import CLASS_ID
from vitjax.resolution import resolution_error

SIM_MAPS = ("vitjax_loop", "vitjax_obstacles")  # `sim`'s default maps: a plain loop and one with obstacles
# --poses NAME -> ((max lateral offset m, max heading error rad, share of the frames), ...)
POSE_SPREADS = {"drift": ((0.05, 0.25, 0.5), (0.16, 0.7, 0.5)),  # on course, drifting
                "lane": ((0.08, 0.35, 1.0),),
                "hard": ((0.05, 0.25, 0.25), (0.16, 0.7, 0.25))}  # + APPROACH_SHARE approaches (below)
# --poses hard, on maps with road objects: this share of the frames is posed before a duckie or duckiebot on
# either lane, part way into the other lane and turned (SimClient.sample_approach): the approaches, lane changes
# and returns of a pass, at curve exits too (hard cases of the closed-loop incidents).
APPROACH_SHARE = 0.5
APPROACH_POSE = {"min_before": 0.25, "max_before": 1.2, "max_offset": 0.3, "max_heading": 0.4}
# --dress-objects: every object drawn at a random size and colour per frame (SimClient.dress_objects), so that
# a duck is not only "something yellow"
DRESS = {"scale": 0.25, "tint": 0.5}
OBJECT_CANDIDATES = 8  # on maps with objects: poses tried per frame, the one seeing most object pixels kept
OBJECT_CLASSES = tuple(CLASS_ID[name] for name in ("duckiebot", "sign", "duck"))


def frame_seed(seed: int, index: int) -> int:
    return seed * 1_000_003 + index


def is_approach(seed: int, index: int, poses: str) -> bool:
    """Whether frame `index` of --poses hard is an approach pose: a pure function of (seed, index)."""
    return poses == "hard" and np.random.default_rng([seed, index, 11]).uniform() < APPROACH_SHARE


def pose_spread(seed: int, index: int, poses: str = "drift") -> tuple[float, float]:
    """(max offset m, max heading rad) of frame `index`: a pure function of (seed, index), by POSE_SPREADS."""
    spreads = POSE_SPREADS[poses]
    if len(spreads) == 1:
        return spreads[0][:2]
    u = np.random.default_rng([seed, index, 7]).uniform()
    edges = np.cumsum([share for _, _, share in spreads])
    offset, heading, _ = spreads[min(int(np.searchsorted(edges, u, side="right")), len(spreads) - 1)]
    return offset, heading


def render_frames(maps, n: int, seed: int, height: int, domain_rand: bool = True, poses: str = "drift",
                  dress: bool = False):
    """Yields (i, stem, rgb, label) for i = 0..n-1, map by map."""
    width = height * 4 // 3
    by_map = {m: [i for i in range(n) if i % len(maps) == k] for k, m in enumerate(maps)}
    bar = None  # created once the first simulator is up, so a start-up error is the only line printed
    try:
        for name, indices in by_map.items():
            if not indices:
                continue
            with SimClient(map_name=name, width=width, height=height, domain_rand=domain_rand, seed=seed) as sim:
                bar = bar or tqdm(total=n, desc="sim frames", unit="frame", disable=not sys.stderr.isatty())
                objects = sim.objects()
                tries = OBJECT_CANDIDATES if objects else 1
                on_road = any(o.get("on_road") and o.get("static") for o in objects)
                for i in indices:
                    sim.reset(seed=frame_seed(seed, i))  # new episode: new domain randomisation draw
                    if dress:
                        sim.dress_objects(frame_seed(seed, i), **DRESS)
                    best = None
                    max_offset, max_heading = pose_spread(seed, i, poses)
                    approach = on_road and is_approach(seed, i, poses)
                    for t in range(tries):
                        pose_seed = frame_seed(seed, i) * OBJECT_CANDIDATES + t
                        frame, _ = sim.sample_approach(pose_seed, **APPROACH_POSE) if approach else \
                            sim.sample_pose(pose_seed, max_offset, max_heading)
                        label = sim.labels().astype(np.int32)
                        seen = int(np.isin(label, OBJECT_CLASSES).sum())
                        if best is None or seen > best[0]:
                            best = (seen, frame, label)
                    yield i, f"{name}_{i:04d}", best[1], best[2]
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()


def generate(args) -> dict:
    if args.n < 1:
        raise ValueError(f"--n must be at least 1, got {args.n}")
    if bad := resolution_error(args.resolution, "--resolution"):
        raise ValueError(bad)
    if args.resolution < 48:
        raise ValueError(f"--resolution must be at least 48, got {args.resolution}")
    info = {"source": "gym-duckietown", "maps": list(args.maps), "seed": args.seed, "resolution": args.resolution}
    spreads = POSE_SPREADS[args.poses]
    if args.poses == "lane":  # the bundled set's record, as it was, so that its command rewrites it byte for byte
        info |= {"max_offset_m": spreads[0][0], "max_heading_rad": spreads[0][1]}
    else:
        info |= {"poses": args.poses, "pose_spreads": [{"max_offset_m": o, "max_heading_rad": h, "share": w}
                                                       for o, h, w in spreads]}
    if args.poses == "hard":
        info |= {"approach_share": APPROACH_SHARE, "approach_pose": APPROACH_POSE}
    if args.dress_objects:
        info["dress_objects"] = DRESS
    info["object_candidates"] = OBJECT_CANDIDATES
    samples = render_frames(args.maps, args.n, args.seed, args.resolution, poses=args.poses,
                            dress=args.dress_objects)
    return voc_writer.write_dataset(args.out, args.n, samples, seed=args.seed, overwrite=args.overwrite, info=info)
