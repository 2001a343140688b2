"""Randomised obstacle layouts: a map's road objects moved to random places along either lane.

    layout = random_layout("vitjax_heldout_obstacles", seed=3)    # a pure function of (map, seed)
    path = write_map(layout, directory)                         # the map YAML with the objects moved
    result = harness.evaluate(policy, "obstacles", map_name=str(path))

A road object is one whose position lies on a road tile (the duckies and duckiebots in the lane; the signs and
the duckies beside the road stay where they are). Each keeps its kind, size and collidability and is put on the
painted centre of a random lane (outer or inner) at a random arclength of the loop, facing along that lane, so
that the set of obstacles is the map's own and only their places change. Two road objects are at least
MIN_SPACING m of loop apart, whichever lanes they are in: one lane is always free beside an object, and a driver
passing one is back in its own lane (LANE_CHANGE-long changes) before the next needs a change. No object is put
within START_CLEAR m of the start line of either direction, where the harness places the robot.
"""
from __future__ import annotations

import math
import zlib
from pathlib import Path

import numpy as np
import yaml

from nav.closedloop import infractions as inf
from nav.closedloop.harness import first_straight, map_path

MIN_SPACING = 1.6  # m of loop between two road objects: a 0.6 m lane change each side of a 0.3 m object + margin
START_CLEAR = 0.9  # m either side of the start line kept free
TRIES = 10_000


class LayoutError(ValueError):
    """A map whose road objects do not fit at MIN_SPACING (one line)."""


def road_objects(spec: dict, track: inf.Track) -> list[str]:
    """Names of the map's objects that stand on a road tile, in the map's order."""
    size = track.tile_size
    return [name for name, o in (spec.get("objects") or {}).items()
            if track.road_coords(o["pos"][0] * size, o["pos"][1] * size) is not None]


def random_layout(map_name: str, seed: int) -> dict:
    """{'map', 'seed', 'objects': {name: {'kind', 'lane' ('outer'|'inner'), 's' (m of loop), 'pos' (tile units),
    'rotate' (deg)}}} for the road objects of sim/maps/MAP_NAME.yaml; the same (map, seed) gives the same layout
    on any machine (numpy's PCG64 seeded with both)."""
    spec = yaml.safe_load(Path(map_path(map_name)).read_text())
    track = inf.Track.from_map(map_path(map_name))
    names = road_objects(spec, track)
    rng = np.random.default_rng([seed, zlib.crc32(map_name.encode())])
    start = first_straight(track)
    for _ in range(TRIES):
        s = np.sort(rng.uniform(0.0, track.length, len(names)))
        gaps = np.diff(np.concatenate([s, s[:1] + track.length]))
        off_start = np.abs((s - start + track.length / 2) % track.length - track.length / 2)
        if len(s) and (gaps.min() < MIN_SPACING or off_start.min() < START_CLEAR):
            continue
        order = rng.permutation(len(names))  # which object goes where: the kinds are shuffled round the loop
        lanes = rng.choice([+1, -1], len(names))
        objects = {}
        for k, name in zip(order, names):
            x, z, angle = track.lane_pose(float(s[k]), int(lanes[k]))
            objects[name] = {"kind": spec["objects"][name]["kind"], "lane": "outer" if lanes[k] > 0 else "inner",
                             "s": round(float(s[k]), 3), "pos": [round(x / track.tile_size, 4),
                                                                 round(z / track.tile_size, 4)],
                             "rotate": round(math.degrees(angle), 2)}
        return {"map": map_name, "seed": int(seed), "objects": objects}
    raise LayoutError(f"{map_name}: {len(names)} road objects do not fit {MIN_SPACING} m apart on a "
                      f"{track.length:.1f} m loop")


def write_map(layout: dict, directory) -> Path:
    """The layout's map file, DIRECTORY/<map>_layout<seed>.yaml: the map with its road objects moved (every
    other key as it was)."""
    spec = yaml.safe_load(Path(map_path(layout["map"])).read_text())
    for name, placed in layout["objects"].items():
        spec["objects"][name] = dict(spec["objects"][name], pos=placed["pos"], rotate=placed["rotate"])
    path = Path(directory) / f"{layout['map']}_layout{layout['seed']}.yaml"
    path.write_text(f"# {layout['map']} with its road objects at random layout {layout['seed']} "
                    "(nav/closedloop/layouts.py)\n" + yaml.safe_dump(spec, sort_keys=False))
    return path
