"""The harness's calibration: painted lines and lane centre against the simulator's own render, and the
privileged driver (nav/closedloop/privileged.py) driving clean laps, charged when offset towards a line.

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_privileged.py
Needs the simulator venv (`bash sim/setup.sh`); without it the simulator tests skip, saying so. About a
minute and a half on two cores: one lap per direction at a 160x120 camera on the lane map and on the held-out
obstacle map, and 8 s per offset and direction.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from nav import evaluate as evaluate_cli
from nav.closedloop import harness as ev
from nav.closedloop import infractions as inf
from nav.closedloop import trajectory_plot
from nav.closedloop.privileged import PrivilegedPolicy, observe
from sim import client as simclient

T = 0.585
needs_sim = pytest.mark.skipif(not simclient.available(),
                               reason="simulator venv missing: run `bash sim/setup.sh`")


@pytest.fixture(scope="module")
def track():
    return inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml")


def test_reference_path_is_the_lane_centre_and_offsets_move_it(track):
    for d in (+1, -1):
        base = PrivilegedPolicy(track).path(d)
        right = PrivilegedPolicy(track, offset=0.07).path(d)
        for k in range(0, len(base["points"]), 37):
            p, h = base["points"][k], base["heading"][k]
            u, wr, wl = track.road_coords(*p)
            assert u == pytest.approx((wr if d > 0 else wl) / 2, abs=0.008)  # the painted centre
            shift = right["points"][k] - p  # 7 cm to the right of the driving direction
            assert np.hypot(*shift) == pytest.approx(0.07, abs=0.003)
            assert np.dot(shift, [math.sin(h), math.cos(h)]) == pytest.approx(0.07, abs=0.003)


def test_privileged_driver_passes_obstacles_in_the_other_lane(track):
    box = np.array([[0.666, 1.845], [0.666, 1.665], [0.797, 1.665], [0.797, 1.845]])  # duckiebot_road_left
    rect = inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_obstacles.yaml")
    path = PrivilegedPolicy(rect, obstacles=[{"corners": box.tolist()}]).path(+1)
    beside = np.abs(path["points"][:, 1] - 1.755) < 0.15  # the stretch next to the box (left column)
    beside &= path["points"][:, 0] < 2 * T
    assert path["lam"][beside].min() == 1.0  # wholly in the inner lane there
    assert path["points"][beside, 0].min() > 0.797 + 0.075 + 0.05  # collision box clear by 5 cm
    assert (path["lam"] == 0).mean() > 0.6  # and back in its own lane for most of the loop


@needs_sim
def test_painted_line_model_within_millimetres_of_a_sharp_render(sim, track):
    """The modelled line middles against a 4096x3072 top-down render (1.4 mm per pixel): on rays across
    every straight and curve tile of the loop, the middle of the rendered yellow / white texels lies within
    a few millimetres of the model (nav/closedloop/infractions.py STRAIGHT_LINES, CURVE_LINES)."""
    sim.set_pose(-5.0, -5.0, 0.0)  # the robot off the map
    hsv = cv2.cvtColor(sim.top_down(4096, 3072), cv2.COLOR_RGB2HSV).astype(int)
    white = (hsv[..., 1] < 60) & (hsv[..., 2] > 150)
    yellow = (hsv[..., 0] >= 15) & (hsv[..., 0] <= 40) & (hsv[..., 1] > 80) & (hsv[..., 2] > 100)
    errors = {"yellow": [], "white": []}
    for s in np.arange(0.03, track.length, 0.05):
        a, b = np.array(track.lane_pose(s, +1)[:2]), np.array(track.lane_pose(s, -1)[:2])
        axis, normal = (a + b) / 2, (a - b) / np.linalg.norm(a - b)  # normal: right of the outer direction
        offsets = np.arange(-0.32, 0.32, 0.0005)
        pts = axis + offsets[:, None] * normal
        px = np.rint(trajectory_plot.world_to_pixel(pts, track.grid, T, hsv.shape)).astype(int)
        for name, mask in (("yellow", yellow), ("white", white)):
            on = np.r_[False, mask[px[:, 1], px[:, 0]], False]
            edges = np.flatnonzero(np.diff(on.astype(int)))
            for lo, hi in zip(edges[::2], edges[1::2] - 1):  # runs of line texels along the normal
                ends = [track.road_coords(*pts[k]) for k in (lo, hi)]
                if offsets[hi] - offsets[lo] < 0.015 or None in ends:
                    continue  # a dash end cut by the ray, or a run off the road
                if len({(int(p[0] // T), int(p[1] // T)) for p in pts[[lo, hi]]}) > 1:
                    continue  # across a tile edge
                u, right, left = track.road_coords(*pts[(lo + hi) // 2])
                targets = [0.0] if name == "yellow" else [right, left]
                err = min(abs(u - t) for t in targets)
                if err < 0.03:  # the line the run belongs to (not the inner white's corner triangle)
                    errors[name].append(err)
    for name, err in errors.items():
        err = np.array(err)
        assert len(err) > 80, name
        assert np.median(err) < 0.003 and np.percentile(err, 90) < 0.006, (name, np.percentile(err, [50, 90]))


@needs_sim
def test_simulator_lane_curve_lies_towards_the_yellow(sim, track):
    """Why the harness does not use get_lane_pos2 as "lane centre": on the painted centre, the simulator
    says the robot is right of its lane (dist > 0) by 2.0 cm on the outer straights, 1.5 cm on the inner
    ones and 2-4.5 cm on the outside of left curves."""
    for d, s_tile, want in ((+1, (1.5, 3.5), 0.0205), (-1, (1.5, 3.5), 0.015), (+1, (5.5, 3.5), 0.0205)):
        s, _ = track.project(s_tile[0] * T, s_tile[1] * T)
        _, info = sim.set_pose(*track.lane_pose(s, d))
        assert info["lane"]["dist"] == pytest.approx(want, abs=0.002)
    corner = np.array([2.0, 2.0]) * T  # tile (1, 1), outer: the outside of a left turn, at 45 degrees
    s, _ = track.project(*(corner + np.array([-1, -1]) / math.sqrt(2) * 0.5 * T))
    _, info = sim.set_pose(*track.lane_pose(s, +1))
    assert 0.02 < info["lane"]["dist"] < 0.05


def _margins(track, run, scene="lane"):
    d = +1 if run["direction"] == "outer" else -1
    det = inf.MinorDetector(track, d, allow_yellow=scene == "obstacles")
    return np.array([det.margin(*p) for p in run["trajectory"] if p is not None])


@needs_sim
def test_privileged_driver_drives_a_clean_lap_each_way(sim, track):
    policy = PrivilegedPolicy(track)
    result = ev.evaluate(policy, "lane", outer=1, inner=1, sim=sim, observe=observe, latency_frames=1)
    for run in result["runs"]:
        assert run["completed"] == 1 and run["minor"] == 0 and run["major"] == 0, run["events"]
        assert _margins(track, run).min() > 0.02  # no body corner within 2 cm of a line
        assert run["laps"][0]["mean_abs_dist"] < 0.01  # on the painted centre, to a few millimetres
        assert run["hold_frames"] == 1
        # AIDO's metrics of a clean lap: survived all of it, one loop of tiles, its speed along the road axis
        aido, (lap,) = run["aido"], run["laps"]
        assert aido["survival_s"] == lap["time"] == aido["lap_time_s"]
        assert aido["distance_tiles"] == pytest.approx(result["loop_length_m"] / T, abs=0.1)
        assert aido["mean_speed_mps"] == lap["mean_speed_mps"] == \
            pytest.approx(result["loop_length_m"] / lap["time"], rel=1e-3)
        assert aido["mean_abs_dev_m"] == lap["mean_abs_dist"]
    # the outer lane is the longer way round the loop's left curves, the inner the shorter: along the axis, the
    # two directions average the driven speed, 0.699 * 0.22 m/s (sim/server.py)
    speeds = [run["aido"]["mean_speed_mps"] for run in result["runs"]]
    assert speeds[0] < speeds[1] and sum(speeds) / 2 == pytest.approx(0.699 * 0.22, rel=0.03)


@needs_sim
@pytest.mark.parametrize("offset", [0.07, -0.07])
def test_offset_driver_is_charged_minors_each_way(sim, track, offset):
    """7 cm towards the white (+) or the yellow (-) line puts a wheel on it within the first straight."""
    policy = PrivilegedPolicy(track, offset=offset)
    for d in (+1, -1):
        run = ev.drive(sim, policy, track, d, 1, observe=observe, max_seconds=8.0, latency_frames=1)
        lines = [e for e in run["events"] if e["kind"] == "minor" and e["reason"] == "line"]
        assert lines, (offset, d)
        off = ev._off_centre(track, d, lines[0]["x"], lines[0]["z"])  # + = right of the lane centre
        # over the line it was pushed towards: a corner reaches a line middle (13 cm from the lane centre) with
        # the body's centre 6.5 cm off centre, less with yaw; 4 cm leaves room for the yaw a busy CPU cannot add
        # (the hold is pinned to one frame)
        assert (off > 0) == (offset > 0) and abs(off) > 0.04


@needs_sim
def test_privileged_driver_is_clean_on_the_held_out_obstacle_map():
    """The held-out L-shaped loop (its right curve, its own objects): the yardstick holds off the training maps."""
    name = ev.HELD_OUT["obstacles"]
    held = inf.Track.from_map(ev.map_path(name))
    assert [t[2] for t in held.tiles].count("right") == 1
    with simclient.SimClient(name, 160, 120) as s:
        policy = PrivilegedPolicy(held, obstacles=s.objects())
        result = ev.evaluate(policy, "obstacles", outer=1, inner=1, sim=s, observe=observe, map_name=name,
                             latency_frames=1)
    assert result["map"] == name
    for run in result["runs"]:
        assert run["completed"] == 1 and run["minor"] == 0 and run["major"] == 0, run["events"]


def test_cli_unknown_map_is_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        evaluate_cli.main(["--baseline", "privileged", "--map", "no_such_map"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "unknown map 'no_such_map' (sim/maps has " in err and "vitjax_heldout" in err


def test_cli_offset_only_for_the_privileged_driver(capsys):
    for args, says in ((["--baseline", "hsv", "--offset", "0.07"], "--offset is for --baseline privileged"),
                       (["--baseline", "privileged", "--offset", "0.5"], "within +-0.2 m")):
        with pytest.raises(SystemExit) as e:
            evaluate_cli.main(args)
        assert e.value.code == 2
        assert says in capsys.readouterr().err


def test_close_up_draws_the_body_where_it_is(track):
    top = np.zeros((3072, 4096, 3), np.uint8)
    x, z = 1.265 * T, 3.2 * T  # outer lane centre, heading south
    img = trajectory_plot.close_up(top, track.grid, T, (x, z), 0.3, track=track,
                                   poses=[(x, z, -math.pi / 2, (255, 40, 40))], text=["caption"])
    assert img.shape == (800, 800, 3)
    ppm = 800 / 0.6
    row = int(round(400 + (0.066 - 0.01) * ppm))  # across the body, just behind its front edge
    reds = np.flatnonzero((img[row, :, 0] > 200) & (img[row, :, 1] < 100) & (img[row, :, 2] < 100))
    assert reds.min() == pytest.approx(400 - 0.065 * ppm, abs=4)  # its sides 6.5 cm each side of the axle
    assert reds.max() == pytest.approx(400 + 0.065 * ppm, abs=4)
    cyan = np.flatnonzero((img[row, :, 1] > 200) & (img[row, :, 2] > 200) & (img[row, :, 0] < 50))
    assert cyan.size and abs(cyan.mean() - (400 - (1.265 - 1.043) * T * ppm)) < 4  # the white line, west
    magenta = np.flatnonzero((img[row, :, 0] > 200) & (img[row, :, 1] < 50) & (img[row, :, 2] > 200))
    assert magenta.size and abs(magenta.mean() - (400 + (1.487 - 1.265) * T * ppm)) < 4  # the yellow, east


class RailSim:
    """Stands in for SimClient: moves the robot 5 cm a step along the lane, `offset` m right of its centre."""

    def __init__(self, track, direction, offset):
        self.track, self.d, self.offset, self.s = track, direction, offset, 0.0

    def _info(self):
        x, z, a = self.track.lane_pose(self.s, self.d)
        x, z = x + self.offset * math.sin(a), z + self.offset * math.cos(a)  # right of the heading
        return np.zeros((2, 2, 3), np.uint8), {"pos": [x, z], "angle": a, "lane": None, "on_road": True,
                                              "collision": False}

    def reset(self, seed=None):
        return self._info()[0]

    def set_pose(self, x, z, angle):
        self.s = self.track.project(x, z)[0]
        return self._info()

    def step(self, v, omega):
        self.s += self.d * 0.05
        return self._info()


class Still:
    def reset(self):
        pass

    def __call__(self, frame):
        return 0.2, 0.0, {}


@pytest.mark.parametrize("direction", [+1, -1])
def test_riding_the_line_for_laps_is_charged_in_every_lap(track, direction):
    rail = RailSim(track, direction, -0.12)  # 12 cm left of the centre: a wheel over the yellow all the way
    run = ev.drive(rail, Still(), track, direction, 3)
    assert run["completed"] == 3 and [lap["minor"] for lap in run["laps"]] == [1, 1, 1]
    assert [e["lap"] for e in run["events"]] == [0, 1, 2]  # one excursion a lap, split at the lap line
    centred = ev.drive(RailSim(track, direction, 0.0), Still(), track, direction, 2)
    assert centred["minor"] == 0 and centred["completed"] == 2
