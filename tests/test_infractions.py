"""Lane geometry, infraction detection and lap counting (nav/closedloop/infractions.py) on synthetic trajectories.

Run from the repo root:  /work/venv/bin/python -m pytest -q tests/test_infractions.py   (no simulator needed)
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from nav.closedloop import infractions as inf

T = 0.585
LOOP = "sim/maps/vitjax_loop.yaml"
OBSTACLES = "sim/maps/vitjax_obstacles.yaml"


@pytest.fixture(scope="module")
def loop():
    return inf.Track.from_map(LOOP)


def test_loop_follows_the_tile_headings(loop):
    # 18 road tiles: 10 straights + 8 quarter circles of radius 0.5 tile (polyline chords: a hair shorter)
    assert len(loop.tiles) == 18
    assert [t[2] for t in loop.tiles].count("right") == 2
    assert loop.length == pytest.approx((10 + 8 * math.pi / 4) * T, abs=0.01)
    assert loop.length < (10 + 8 * math.pi / 4) * T
    rect = inf.Track.from_map(OBSTACLES)
    assert len(rect.tiles) == 18 and rect.grid == (8, 7)
    assert rect.length == pytest.approx((14 + 4 * math.pi / 4) * T, abs=0.01)


def test_lane_centres_are_the_middles_of_the_painted_lanes(loop):
    # left column (heading S, right = west): yellow middle at x = 1.487 tiles, whites at 1.043 and 1.963;
    # the outer lane's centre is at 1.265, the inner one's at 1.725 (the simulator's lane curve: 1.3 / 1.7)
    s, u = loop.project(1.5 * T, 3.0 * T)
    assert u == pytest.approx(0.0, abs=1e-9)
    x, z, a = loop.lane_pose(s, +1)
    assert (x / T, z / T, a) == pytest.approx((1.265, 3.0, -math.pi / 2))
    x, z, a = loop.lane_pose(s, -1)
    assert (x / T, z / T, a) == pytest.approx((1.725, 3.0, math.pi / 2))


def test_lane_pose_is_the_painted_centre_everywhere(loop):
    for s in np.linspace(0, loop.length, 385)[:-1]:
        for d in (+1, -1):
            x, z, a = loop.lane_pose(s, d)
            s2, _ = loop.project(x, z)
            assert (s2 - s + loop.length / 2) % loop.length - loop.length / 2 == pytest.approx(0, abs=0.03)
            u, right, left = loop.road_coords(x, z)
            # the middle between the yellow and white middles, but for the +-10 cm smoothing of the
            # <= 1 cm steps in the paint where two tile textures meet
            assert u == pytest.approx((right if d > 0 else left) / 2, abs=0.008)
            a2 = loop.lane_pose(s + d * 0.01, d)[2]
            assert abs((a2 - a + math.pi) % (2 * math.pi) - math.pi) < 0.2  # no kinks


def test_progress_counts_laps_both_ways(loop):
    s0 = 1.0
    for d in (+1, -1):
        p = inf.Progress(loop, d, s0)
        for k in range(1, 2 * 200 + 31):  # 2 laps and a bit, in steps of L / 200, wrapping at L
            p.update((s0 + d * k * loop.length / 200) % loop.length)
        assert p.laps == 2
        assert p.value == pytest.approx(2.15 * loop.length)
    back = inf.Progress(loop, +1, s0)
    for k in range(1, 50):
        back.update((s0 - k * 0.05) % loop.length)  # driving the wrong way
    assert back.value == pytest.approx(-49 * 0.05) and back.laps == -1


def test_footprint_corners():
    c = inf.footprint(1.0, 2.0, 0.0)  # heading east: body 0.114 m behind to 0.066 m ahead, 0.065 each side
    assert sorted(map(tuple, np.round(c, 6))) == [(0.886, 1.935), (0.886, 2.065), (1.066, 1.935), (1.066, 2.065)]
    north = inf.footprint(0.0, 0.0, math.pi / 2)  # heading north (-z): the front corners have z = -0.066
    assert np.isclose(north[:, 1].min(), -0.066) and np.isclose(north[:, 0].max(), 0.065)


def test_painted_lines_on_straights_and_curves(loop):
    u, right, left = loop.road_coords(1.5 * T, 3.2 * T)  # left column axis (heading S: right = west)
    assert (u, right, left) == pytest.approx((-0.013 * T, 0.444 * T, -0.476 * T))  # yellow 7.6 mm right
    assert loop.road_coords(1.3 * T, 3.2 * T)[0] == pytest.approx(0.187 * T)
    # curve tile (1, 1), outer loop turns left around the corner (2, 2): lines bulge out at 45 degrees
    o = np.array([2.0, 2.0]) * T
    mid = o + np.array([-1.0, -1.0]) / math.sqrt(2) * 0.584 * T
    u, right, left = loop.road_coords(*mid)
    assert u == pytest.approx(0.0, abs=1e-9) and right == pytest.approx((1.089 - 0.584) * T)
    assert left == pytest.approx((0.040 - 0.584) * T)
    entry = o + np.array([-0.001, -0.511]) * T  # entry edge (east, heading W): the yellow at 0.511
    assert loop.road_coords(*entry)[0] == pytest.approx(0.0, abs=1e-3)
    exit_ = o + np.array([-0.516, -0.001]) * T  # exit edge (south): at 0.516 (the texture is not symmetric)
    assert loop.road_coords(*exit_)[0] == pytest.approx(0.0, abs=1e-3)
    # curve_right (4, 2) (outer: S -> W around the corner (4, 2)): curve_left's radii, angles reversed
    o = np.array([4.0, 2.0]) * T
    exit_ = o + np.array([0.001, 0.516]) * T  # exit edge (west), 90 degrees: curve_left's 0 degrees, 0.511
    assert loop.road_coords(*exit_)[0] == pytest.approx((0.511 - 0.516) * T, abs=1e-4)
    # across the hairpin: tile (2, 2) is road but not next to (1, 2) along the loop
    assert loop.road_coords(2.05 * T, 2.5 * T) is not None
    assert loop.road_coords(2.05 * T, 2.5 * T, home=(1, 2)) is None
    assert loop.road_coords(3.5 * T, 3.5 * T) is None  # grass


SOUTH, NORTH = -math.pi / 2, math.pi / 2


def test_minor_margin_of_a_centred_robot(loop):
    # on the painted centre the body (half-width 0.065) has the same room to both lines: outer lane
    # 0.444 tile wide (0.065 m each side), inner lane 0.476 (0.074)
    for det, x, heading, room in ((inf.MinorDetector(loop, +1), 1.265 * T, SOUTH, 0.222 * T - 0.065),
                                  (inf.MinorDetector(loop, -1), 1.725 * T, NORTH, 0.238 * T - 0.065)):
        assert det.margin(x, 3.2 * T, heading) == pytest.approx(room)
        assert det.margin(x - 0.01, 3.2 * T, heading) == pytest.approx(room - 0.01)  # 1 cm west
        assert det.margin(x + 0.01, 3.2 * T, heading) == pytest.approx(room - 0.01)  # 1 cm east
    west = inf.MinorDetector(loop, +1).margin(1.3 * T - 0.03, 3.2 * T, SOUTH)  # 3 cm towards the white
    assert west == pytest.approx((1.3 - 1.043) * T - 0.065 - 0.03)


def test_minor_counts_each_excursion_once(loop):
    det = inf.MinorDetector(loop, +1)
    z = np.linspace(2.2 * T, 4.8 * T, 900)  # down the left column's straights, outer lane
    offset = 0.10 * np.sin(2 * math.pi * np.arange(900) / 300)  # 3 swings west (white), 3 east (yellow)
    events = [det.update(k / 30, 1.3 * T + dx, zz, SOUTH) for k, (dx, zz) in enumerate(zip(offset, z))]
    assert events.count("line") == 6 and det.count == 6
    jitter = inf.MinorDetector(loop, +1)  # hovering on the yellow line: one excursion, not thirty
    for k in range(60):
        jitter.update(k / 30, 1.3 * T + 0.052 + (0.004 if k % 2 else -0.004), 3.0 * T, SOUTH)
    assert jitter.count == 1
    jitter.update(2.0, 1.3 * T + 0.052 - 0.02, 3.0 * T, SOUTH)  # back inside by more than the hysteresis
    jitter.update(2.1, 1.3 * T + 0.06, 3.0 * T, SOUTH)
    assert jitter.count == 2


def test_minor_heading_swings_the_corners(loop):
    det = inf.MinorDetector(loop, +1)
    # turned 0.6 rad left (towards the yellow): the front-left corner is 0.066 sin + 0.065 cos to the left
    assert det.margin(1.3 * T, 3.2 * T, SOUTH + 0.6) == pytest.approx(
        0.187 * T - 0.066 * math.sin(0.6) - 0.065 * math.cos(0.6))
    x = 1.3 * T + 0.03  # 3 cm towards the yellow: inside when straight, over the line when turned
    assert det.margin(x, 3.2 * T, SOUTH) > 0 > det.margin(x, 3.2 * T, SOUTH + 0.6)


def test_minor_obstacle_scene_allows_the_yellow_line(loop):
    lane, obst = inf.MinorDetector(loop, +1), inf.MinorDetector(loop, +1, allow_yellow=True)
    for det in (lane, obst):
        for k, dx in enumerate([0.0, 0.06, 0.2, 0.234, 0.0, -0.095, 0.0]):  # over yellow, then white
            det.update(k, 1.3 * T + dx, 3.2 * T, SOUTH)
    assert lane.count == 2 and obst.count == 1
    # driving the other lane: the far white (x = 1.963 tiles) is 0.663 tile from x = 1.3
    far = 0.663 * T - 0.065
    assert obst.margin(1.3 * T + far + 0.005, 3.2 * T, SOUTH) < 0 < obst.margin(1.3 * T + far - 0.005, 3.2 * T, SOUTH)


def test_minor_off_the_robots_road_is_a_crossing(loop):
    det = inf.MinorDetector(loop, -1)  # inner lane of the left column, next to the hairpin tile (2, 2)
    assert det.margin(1.95 * T, 2.5 * T, NORTH) == -1.0


def test_minor_cancel_when_it_becomes_major(loop):
    det = inf.MinorDetector(loop, +1)
    det.update(0.0, 1.3 * T - 0.1, 3.2 * T, SOUTH)
    assert det.count == 1 and det.open is not None
    det.cancel()
    assert det.count == 0 and det.open is None


def info(on_road=True, collision=False):
    return {"on_road": on_road, "collision": collision}


def test_major_off_road_and_collision():
    det = inf.MajorDetector()
    assert det.update(0.0, info(), 0.0) is None
    assert det.update(0.1, info(on_road=False), 0.01) == "off-road"
    assert det.update(0.13, info(on_road=False), 0.01) is None  # latched: one event, not one per frame
    det.restart(0.2, 0.02)  # the harness put the robot back
    assert det.update(0.2, info(collision=True), 0.02) == "collision"
    assert det.count == 2


def test_major_light_contact_is_minor_in_the_obstacle_scene():
    det = inf.MajorDetector(contact_is_minor=True, contact_s=0.5)
    got = [det.update(k / 30, info(collision=k < 9), k * 0.005) for k in range(12)]  # 0.27 s of contact
    assert got.count("contact") == 1 and det.contacts == 1 and det.count == 0
    long = [det.update(1 + k / 30, info(collision=True), 0.1 + k * 0.005) for k in range(20)]  # 0.63 s
    assert long.count("collision") == 1 and det.count == 1


def test_major_stuck_without_progress():
    det = inf.MajorDetector(stuck_s=4.0, stuck_m=0.05)
    moving = [det.update(k / 30, info(), k * 0.005) for k in range(300)]  # 0.15 m/s for 10 s
    assert set(moving) == {None}
    still = [det.update(10 + k / 30, info(), 1.5) for k in range(150)]  # then parked for 5 s
    assert still.count("stuck") == 1 and det.count == 1
    assert 3.9 < still.index("stuck") / 30 < 4.1
    det.restart(20.0, 1.5)
    assert det.update(21.0, info(), 1.5) is None


def test_map_errors_are_one_line(tmp_path):
    bad = tmp_path / "open.yaml"
    bad.write_text("tiles:\n- [floor, straight/E, straight/E, floor]\ntile_size: 0.585\n")
    with pytest.raises(inf.MapError, match="does not close into a loop"):
        inf.Track.from_map(str(bad))
    nohead = tmp_path / "nohead.yaml"
    nohead.write_text("tiles:\n- [curve_left, straight]\n")
    with pytest.raises(inf.MapError, match="no driving heading"):
        inf.Track.from_map(str(nohead))
    with pytest.raises(inf.MapError, match="cannot read map") as e:
        inf.Track.from_map(str(tmp_path / "missing.yaml"))
    assert "\n" not in str(e.value)
