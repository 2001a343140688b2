"""Closed-loop evaluation harness (nav/evaluate.py) and its trajectory plot (nav/closedloop/trajectory_plot.py).

Run from the repo root:  /work/venv/bin/python -m pytest -q tests/test_evaluate.py
Simulator tests (160x120 camera, short episodes) need the simulator venv (`bash sim/setup.sh`); without
it they skip, saying so. The CLI argument tests need no simulator.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from nav import evaluate as evaluate_cli
from nav.closedloop import harness as ev
from nav.closedloop import trajectory_plot
from nav.closedloop.hsv_baseline import HsvPolicy
from sim import client as simclient
from vitjax import fastest

needs_sim = pytest.mark.skipif(not simclient.available(),
                               reason="simulator venv missing: run `bash sim/setup.sh`")


class Oracle:
    """Privileged PD on the simulator's lane pose (fed through evaluate's `observe` hook)."""

    name = "oracle"
    reads_camera = False  # the harness skips the camera render

    def __init__(self, kd=10.0, ka=4.0):
        self.kd, self.ka, self.info, self.calls = kd, ka, None, 0

    def reset(self):
        pass

    def __call__(self, frame):
        self.calls += 1
        lane = (self.info or {}).get("lane")
        if lane is None:
            return 0.22, 0.0, {}
        return 0.22, self.kd * lane["dist"] + self.ka * lane["angle_rad"], {}


def observe(policy, info):
    policy.info = info


class Turner:
    """Constant hard left turn: leaves the lane and the road."""

    name = "turner"

    def __init__(self, delay_s=0.0):
        self.delay_s, self.resets = delay_s, 0

    def reset(self):
        self.resets += 1

    def __call__(self, frame):
        if self.delay_s:
            time.sleep(self.delay_s)
        return 0.3, 6.0, {}


class RecordingSim:
    """Stands in for SimClient: keeps the robot where it was put and records every command."""

    def __init__(self):
        self.commands, self.pose = [], (0.0, 0.0, 0.0)

    def _info(self):
        x, z, a = self.pose
        return {"pos": [x, z], "angle": a, "lane": {"dist": 0.0, "angle_rad": 0.0, "dot_dir": 1.0},
                "on_road": True, "collision": False}

    def reset(self, seed=None, pose=None):
        return np.zeros((120, 160, 3), np.uint8)

    def set_pose(self, x, z, angle):
        self.pose = (x, z, angle)
        return self.reset(), self._info()

    def step(self, v, omega):
        self.commands.append((v, omega))
        return self.reset(), self._info()


class Counter:
    """omega = how many times it has been called (the warm-up call is 0)."""

    def __init__(self):
        self.n = -1

    def reset(self):
        pass

    def __call__(self, frame):
        self.n += 1
        return 0.2, float(self.n), {}


def test_delay_applies_each_command_one_compute_time_late():
    track = ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml")
    now, late = RecordingSim(), RecordingSim()
    ev.drive(now, Counter(), track, +1, 1, max_seconds=6 / 30, latency_frames=2)
    ev.drive(late, Counter(), track, +1, 1, max_seconds=6 / 30, latency_frames=2, delay=True)
    assert [w for _, w in now.commands] == [1, 1, 2, 2, 3, 3]  # each held 2 frames
    assert [w for _, w in late.commands] == [0, 0, 1, 1, 2, 2]  # and, with --delay, after its compute


def test_a_timed_policy_hears_how_long_each_command_was_held():
    """A policy with `held` (its state moves with time) is told frames held / frame rate after each command."""
    class Timed(Counter):
        def __init__(self):
            super().__init__()
            self.held_s = []

        def held(self, seconds):
            self.held_s.append(seconds)

    track = ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml")
    policy = Timed()
    ev.drive(RecordingSim(), policy, track, +1, 1, max_seconds=9 / 30, latency_frames=3)
    assert policy.held_s == pytest.approx([3 / 30] * 3)


def test_a_robot_that_never_moves_is_stuck():
    track = ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml")
    run = ev.drive(RecordingSim(), Counter(), track, -1, 1, max_seconds=10.0)
    stuck = [e for e in run["events"] if e["kind"] == "major"]
    assert [e["reason"] for e in stuck][:2] == ["stuck", "stuck"]
    assert 4.0 < stuck[0]["t"] < 4.1  # no progress for 4 s
    assert run["major"] == len(stuck) and run["completed"] == 0


@needs_sim
def test_oracle_completes_a_lap_without_major_infractions(sim):
    result = ev.evaluate(Oracle(), "lane", outer=1, inner=0, sim=sim, observe=observe, latency_frames=1)
    (run,) = result["runs"]
    assert run["direction"] == "outer" and run["completed"] == 1 and run["major"] == 0
    (lap,) = run["laps"]
    assert set(lap) >= {"lap", "minor", "major", "time", "mean_abs_dist"}
    # one loop (9.5 m) at about 0.70 * 0.22 m/s; the lane keeps |dist| a few cm
    assert 50 < lap["time"] < 90 and lap["mean_abs_dist"] < 0.06
    assert run["progress_m"] >= result["loop_length_m"]
    assert lap["minor"] == sum(e["kind"] == "minor" and not e.get("cancelled") for e in run["events"])
    assert run["hold_frames"] == 1  # as pinned (test_slow_policy_holds_commands_for_its_compute_time measures it)
    closed = [e["seconds"] for e in run["events"] if "seconds" in e]
    assert all(d > 0 for d in closed) and lap["line_seconds"] == pytest.approx(sum(closed), abs=0.2)


@needs_sim
def test_leaving_the_road_is_a_major_infraction_and_the_robot_is_put_back(sim):
    turner = Turner()
    run = ev.drive(sim, turner, ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml"), -1, 1,
                   max_seconds=12.0, latency_frames=1)
    majors = [e for e in run["events"] if e["kind"] == "major"]
    assert len(majors) >= 2 and run["major"] == len(majors) and run["completed"] == 0
    assert majors[0]["reason"] in ("off-road", "stuck")
    assert turner.resets >= 2 + len(majors)  # episode start, warm-up, then once per recovery
    assert run["aido"]["survival_s"] == majors[0]["t"] < run["laps"][0]["time"]  # AIDO ends at the first crash
    assert run["aido"]["lap_time_s"] is None  # no lap completed
    # the recovery pose is on the painted inner lane centre (x = 1.725 tiles going north at the start
    # straight: 0.225 tile left of the axis), not on the simulator's lane curve (x = 1.7)
    x, z, a = majors[0]["recovered_to"]
    assert ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml").project(x, z)[1] == \
        pytest.approx(-0.225 * 0.585, abs=0.005)
    k = run["trajectory"].index(None)  # the path breaks at the recovery, then resumes on the road
    assert run["trajectory"][k + 1] == pytest.approx([x, z, a], abs=1e-6)
    assert run["laps"][0].get("unfinished")


@needs_sim
def test_slow_policy_holds_commands_for_its_compute_time(sim):
    track = ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml")
    slow = ev.drive(sim, Turner(delay_s=0.1), track, +1, 1, max_seconds=2.0)
    assert slow["hold_frames"] == 3  # 0.1 s at 30 fps
    fixed = ev.drive(sim, Oracle(), track, +1, 1, max_seconds=1.0, latency_frames=5, observe=observe)
    assert fixed["hold_frames"] == 5 and fixed["steps"] == 30


@needs_sim
def test_hsv_baseline_gives_finite_commands_and_a_lap_count(sim):
    commands = []

    class Recording(HsvPolicy):
        def __call__(self, frame):
            v, omega, out = super().__call__(frame)
            commands.append((v, omega))
            return v, omega, out

    result = ev.evaluate(Recording(task="lane", resolution=160), "lane", outer=1, inner=0, sim=sim,
                         max_seconds=8.0, latency_frames=1)
    (run,) = result["runs"]
    assert len(commands) > 100 and all(math.isfinite(v) and math.isfinite(w) for v, w in commands)
    assert any(w != 0 for _, w in commands)  # it does steer on what it sees
    assert run["completed"] == 0 and run["progress_m"] > 0.5 and len(run["laps"]) == 1
    text = ev.table(result, "hsv", 160)
    assert "outer" in text and " 0/1 " in text


@needs_sim
def test_top_down_pixels_land_on_the_right_tiles(sim):
    track = ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml")
    sim.set_pose(*track.lane_pose(0.0, +1))  # the robot (drawn too) out of the way, at s = 0
    image = sim.top_down()
    # both lane centres (asphalt, between the painted lines) every 0.3 m, away from the robot
    road = [track.lane_pose(s, d)[:2] for s in np.arange(0.5, track.length - 0.5, 0.3) for d in (+1, -1)]
    grass = [(3.5 * track.tile_size, 3.5 * track.tile_size), (0.5 * track.tile_size, 6.5 * track.tile_size)]

    def colour(points):
        px = np.rint(trajectory_plot.world_to_pixel(points, track.grid, track.tile_size, image.shape))
        return image[px[:, 1].astype(int), px[:, 0].astype(int)].astype(int)

    asphalt, green = colour(road), colour(grass)
    assert (asphalt.max(axis=1) < 110).all()  # dark grey road
    assert (green[:, 1] > green[:, 0] + 20).all()  # grass: green dominates
    road = road[::2]
    runs = [{"direction": "outer", "trajectory": [list(p) for p in road[:5]] + [None] + [list(road[6])],
             "events": [{"kind": "minor", "x": road[2][0], "z": road[2][1]},
                        {"kind": "major", "x": road[4][0], "z": road[4][1], "reason": "off-road",
                         "recovered_to": [road[6][0], road[6][1], 0.0]}]}]
    drawn = trajectory_plot.draw(image, track.grid, track.tile_size, runs)
    assert drawn.shape == image.shape and (drawn != image).any()
    c, r = np.rint(trajectory_plot.world_to_pixel([road[4]], track.grid, track.tile_size, image.shape))[0]
    assert tuple(drawn[int(r), int(c)]) == trajectory_plot.MAJOR


@needs_sim
def test_painted_line_model_lands_on_the_rendered_lines(sim):
    """nav/closedloop/infractions' line positions (from the tile textures) against the simulator's own top-down
    render: walking the loop every 2 cm, the modelled white-line middles land on white pixels, the yellow
    one on (dashed) yellow, and the lane centres on neither."""
    track = ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml")
    sim.set_pose(*track.lane_pose(0.0, +1))
    hsv = cv2.cvtColor(sim.top_down(), cv2.COLOR_RGB2HSV)
    found = {"white_right": [], "white_left": [], "yellow": [], "lane": []}
    for s in np.arange(0.05, track.length, 0.02):
        a, b = np.array(track.lane_pose(s, +1)[:2]), np.array(track.lane_pose(s, -1)[:2])
        axis, normal = (a + b) / 2, (a - b) / np.linalg.norm(a - b)  # normal: right of the outer direction
        u, right, left = track.road_coords(*axis)
        for key, target in (("white_right", right), ("white_left", left), ("yellow", 0.0), ("lane", right / 2)):
            p = axis.copy()
            for _ in range(20):  # walk along the normal to where the model puts u = target
                here = track.road_coords(*p)
                if here is None:  # stepped onto the next tile: keep the last point
                    break
                p = p + (target - here[0]) * normal
            c, r = np.rint(trajectory_plot.world_to_pixel([p], track.grid, track.tile_size, hsv.shape))[0]
            found[key].append(hsv[int(r), int(c)])
    rate = {}
    for key, px in found.items():
        px = np.array(px).astype(int)
        rate[key] = (((px[:, 1] < 60) & (px[:, 2] > 150)).mean(),
                     ((px[:, 0] >= 15) & (px[:, 0] <= 40) & (px[:, 1] > 80)).mean())  # (white, yellow)
    assert rate["white_right"][0] > 0.9 and rate["white_left"][0] > 0.8  # measured 0.97, 0.90
    assert rate["yellow"][1] > 0.4  # dashes: measured 0.57
    assert max(rate["lane"]) < 0.02


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "nav.evaluate", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("args, says", [
    ([], "one of the arguments --run --baseline is required"),
    (["--baseline", "hsv", "--resolution", "250"], "multiple of 8"),
    (["--baseline", "hsv", "--sim-resolution", "640by480"], "WIDTHxHEIGHT"),
    (["--baseline", "hsv", "--laps", "0"], "at least one lap"),
    (["--baseline", "hsv", "--scene", "city"], "invalid choice"),
    (["--baseline", "hsv", "--latency-frames", "0"], "--latency-frames"),
    (["--baseline", "hsv", "--json", "/no/such/dir/out.json"], "no such directory"),
    (["--run", "/no/such/run"], "holds no trained model"),
])
def test_cli_bad_arguments_are_one_line_exit_2(args, says, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate_cli.main(args)
    assert e.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and says in lines[0] and lines[0].startswith("evaluate: error:")


def test_cli_process_exits_2_without_traceback():
    r = run_cli("--run", "/no/such/run", "--resolution", "240", timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "holds no trained model" in r.stderr


@needs_sim
def test_cli_writes_table_json_and_png(tmp_path):
    out_json, out_png = tmp_path / "eval.json", tmp_path / "eval.png"
    r = run_cli("--baseline", "hsv", "--scene", "lane", "--laps", "1", "--resolution", "160",
                "--sim-resolution", "160x120", "--max-seconds", "4", "--json", str(out_json),
                "--plot", str(out_png))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Model" in r.stdout and "hsv (dt-core)" in r.stdout and "inner" in r.stdout
    data = json.loads(out_json.read_text())
    assert data["scene"] == "lane" and data["model"] == "hsv (dt-core)" and data["resolution"] == 160
    assert data["command"].startswith("python -m nav.evaluate --baseline hsv") and data["max_seconds"] == 4.0
    (run,) = data["runs"]
    assert run["direction"] == "inner" and run["laps"][0]["lap"] == 1 and run["steps"] == 120
    image = cv2.imread(str(out_png))
    assert image is not None and image.shape == (600, 800, 3)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A run of `train.run --preset sim` (the closed-loop driver's recipe: ViT-1, MLP head, both phases) on the
    bundled dataset, shortened (64x64, one short epoch per phase) so that the closed-loop smoke test drives a
    model that really went through training."""
    from train import run as train_run

    run = tmp_path_factory.mktemp("run") / "cpu"
    data = Path(__file__).resolve().parents[1] / "data" / "duckietown_sim"
    assert train_run.main(["--data", str(data), "--init", "random", "--preset", "sim",
                           "--resolution", "64", "--epochs-head", "1", "--epochs-finetune", "1",
                           "--epoch-size", "16", "--workers", "1", "--out", str(run)]) == 0
    return run


@needs_sim
def test_cli_drives_a_trained_model_directory(trained_run, tmp_path):
    out_json = tmp_path / "vit.json"
    r = run_cli("--run", str(trained_run), "--scene", "obstacles", "--outer", "1", "--resolution", "64",
                "--sim-resolution", "160x120", "--max-seconds", "2", "--latency-frames", "2",
                "--json", str(out_json))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "vit-1" in r.stdout and "64p" in r.stdout
    data = json.loads(out_json.read_text())
    (run,) = data["runs"]
    assert data["scene"] == "obstacles" and data["map"] == "vitjax_obstacles" and data["source"] == str(trained_run)
    assert run["direction"] == "outer" and run["steps"] == 60 and run["hold_frames"] == 2


@needs_sim
def test_cli_trained_model_drives_the_held_out_map(trained_run, tmp_path):
    """The sim recipe's model on the map no training frame comes from, in what runs fastest here (auto)."""
    out_json = tmp_path / "held_out.json"
    r = run_cli("--run", str(trained_run), "--scene", "lane", "--map", "vitjax_heldout", "--outer", "1",
                "--resolution", "64", "--sim-resolution", "160x120", "--max-seconds", "20", "--latency-frames", "2",
                "--json", str(out_json))
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out_json.read_text())
    assert data["map"] == "vitjax_heldout" and data["model"] == "vit-1"
    choice = data["execution_choice"]  # measured here (or read back from this machine's cache)
    assert choice["chosen_by"] in ("measured", "cached") and choice["winner"] == min(choice["ms"], key=choice["ms"].get)
    dtype, attention = fastest.CANDIDATES[choice["winner"]]
    assert (data["compute_dtype"], data["attention"]) == (dtype or "float32", attention)
    (run,) = data["runs"]
    # 20 s x 30 fps = 600 frames, the last command's hold (2 frames) may run one over; or a lap within them
    assert run["completed"] == 1 or (600 <= run["steps"] <= 601 and run["laps"][-1]["unfinished"])


@pytest.fixture(scope="module")
def cnn_run(tmp_path_factory):
    """The CPU preset with the paper's 24-layer CNN backbone (`--arch cnn24`), shortened like `trained_run`."""
    from train import run as train_run

    run = tmp_path_factory.mktemp("run") / "cnn24"
    data = Path(__file__).resolve().parents[1] / "data" / "duckietown_sim"
    assert train_run.main(["--data", str(data), "--init", "random", "--arch", "cnn24", "--preset", "cpu",
                           "--resolution", "64", "--epochs-head", "1", "--epochs-finetune", "1",
                           "--epoch-size", "16", "--workers", "1", "--out", str(run)]) == 0
    return run


@needs_sim
def test_cpu_preset_cnn_trains_evaluates_and_drives_a_lap(cnn_run, tmp_path):
    from train import evaluate as train_evaluate

    data = Path(__file__).resolve().parents[1] / "data" / "duckietown_sim"
    scores = tmp_path / "scores.json"
    assert train_evaluate.main(["--run", str(cnn_run), "--data", str(data), "--resolution", "64", "128",
                                "--workers", "1", "--json", str(scores)]) == 0
    results = json.loads(scores.read_text())["results"]
    assert results["64"]["patches"] == 15 * 64 and results["128"]["patches"] == 15 * 256  # the 15 test frames
    out_json = tmp_path / "cnn.json"
    r = run_cli("--run", str(cnn_run), "--scene", "lane", "--outer", "1", "--resolution", "64",
                "--sim-resolution", "160x120", "--max-seconds", "90", "--latency-frames", "2",
                "--json", str(out_json), timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out_json.read_text())
    assert data["model"] == "cnn24" and data["source"] == str(cnn_run)
    (run,) = data["runs"]
    assert run["completed"] == 1, run  # the harness puts the robot back after an excursion: a lap gets driven
