"""Random obstacle layouts (nav/closedloop/layouts.py): a pure function of (map, seed), the spacing and free-lane
rules, the map file they are driven on, nav.evaluate's flags, and the privileged driver clean on one of them.

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_layouts.py
"""
from __future__ import annotations

import collections

import numpy as np
import pytest
import yaml

from nav import evaluate as evaluate_cli
from nav.closedloop import harness as ev
from nav.closedloop import infractions as inf
from nav.closedloop import layouts
from nav.closedloop.privileged import PrivilegedPolicy, observe
from sim import client as simclient

MAPS = ("vitjax_obstacles", "vitjax_heldout_obstacles")
needs_sim = pytest.mark.skipif(not simclient.available(), reason="simulator venv missing: run `bash sim/setup.sh`")


def _spec(map_name):
    return yaml.safe_load(open(ev.map_path(map_name)))


@pytest.mark.parametrize("map_name", MAPS)
def test_a_layout_is_a_function_of_map_and_seed(map_name):
    assert layouts.random_layout(map_name, 3) == layouts.random_layout(map_name, 3)
    places = {tuple(o["pos"]) for seed in range(5) for o in layouts.random_layout(map_name, seed)["objects"].values()}
    assert len(places) == 5 * 4  # four road objects, moved differently by every seed
    assert layouts.random_layout(map_name, 3) != layouts.random_layout(MAPS[MAPS.index(map_name) - 1], 3)


@pytest.mark.parametrize("map_name", MAPS)
def test_the_map_own_road_objects_on_a_lane_centre_spaced_and_off_the_start(map_name):
    track = inf.Track.from_map(ev.map_path(map_name))
    spec = _spec(map_name)
    road = layouts.road_objects(spec, track)
    assert len(road) == 4 and all("_road_" in name for name in road)  # the duckies and duckiebots in the lane
    start = ev.first_straight(track)
    for seed in range(40):
        layout = layouts.random_layout(map_name, seed)
        objects = layout["objects"]
        assert collections.Counter(o["kind"] for o in objects.values()) == \
            collections.Counter(spec["objects"][n]["kind"] for n in road)
        s = np.sort([o["s"] for o in objects.values()])
        gaps = np.diff(np.r_[s, s[0] + track.length])
        assert gaps.min() >= layouts.MIN_SPACING  # never two objects beside each other: one lane stays free
        assert min(abs((v - start + track.length / 2) % track.length - track.length / 2) for v in s) >= \
            layouts.START_CLEAR
        for o in objects.values():
            x, z = np.array(o["pos"]) * track.tile_size
            direction = +1 if o["lane"] == "outer" else -1
            lx, lz, angle = track.lane_pose(o["s"], direction)
            assert np.hypot(x - lx, z - lz) < 1e-3 and o["rotate"] == pytest.approx(np.degrees(angle), abs=0.01)
            assert track.road_coords(x, z) is not None


def test_the_layout_map_moves_only_the_road_objects(tmp_path):
    name = MAPS[1]
    layout = layouts.random_layout(name, 7)
    path = layouts.write_map(layout, tmp_path)
    assert path == tmp_path / f"{name}_layout7.yaml"
    before, after = _spec(name), yaml.safe_load(path.read_text())
    assert after["tiles"] == before["tiles"] and after["tile_size"] == before["tile_size"]
    for obj, was in before["objects"].items():
        now = after["objects"][obj]
        if obj in layout["objects"]:
            assert now["pos"] == layout["objects"][obj]["pos"] and now["rotate"] == layout["objects"][obj]["rotate"]
            assert {k: now[k] for k in ("kind", "height", "static")} == {k: was[k] for k in ("kind", "height", "static")}
        else:
            assert now == was
    assert inf.Track.from_map(ev.map_path(str(path))).length == pytest.approx(inf.Track.from_map(ev.map_path(name)).length)


def test_a_map_whose_objects_do_not_fit_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(layouts, "MIN_SPACING", 5.0)  # four objects 5 m apart on a 9.8 m loop cannot be
    with pytest.raises(layouts.LayoutError, match=r"vitjax_heldout_obstacles: 4 road objects do not fit 5.0 m apart"):
        layouts.random_layout(MAPS[1], 0)


@pytest.mark.parametrize("argv, says", [
    (["--scene", "lane", "--layout", "random"], "--layout random moves the road objects: it needs --scene obstacles"),
    (["--scene", "obstacles", "--seed", "3"], "--seed picks a random layout: it needs --layout random"),
    (["--scene", "obstacles", "--layout", "random", "--seed", "-1"], "--seed must be 0..4294967295, got -1"),
])
def test_layout_flags_are_checked_in_one_line(capsys, argv, says):
    with pytest.raises(SystemExit) as e:
        evaluate_cli.main(["--baseline", "privileged", *argv])
    assert e.value.code == 2 and capsys.readouterr().err.splitlines() == [f"evaluate: error: {says}"]


@needs_sim
def test_privileged_driver_is_clean_on_a_random_layout(tmp_path):
    """The yardstick on moved obstacles: one inner lap round the held-out loop of layout 0 (an object in each
    lane, the duckiebot in the inner lane passed in the outer one)."""
    name = MAPS[1]
    layout = layouts.random_layout(name, 0)
    assert {o["lane"] for o in layout["objects"].values()} == {"outer", "inner"}
    path = str(layouts.write_map(layout, tmp_path))
    track = inf.Track.from_map(ev.map_path(path))
    with simclient.SimClient(path, 160, 120) as s:
        boxes = s.objects()
        moved = {(round(o["x"] / track.tile_size, 4), round(o["z"] / track.tile_size, 4)) for o in boxes}
        assert {tuple(o["pos"]) for o in layout["objects"].values()} <= moved  # the simulator has them there
        result = ev.evaluate(PrivilegedPolicy(track, obstacles=boxes), "obstacles", outer=0, inner=1, sim=s,
                             observe=observe, map_name=path, latency_frames=1)
    (run,) = result["runs"]
    assert run["completed"] == 1 and run["minor"] == 0 and run["major"] == 0, run["events"]
