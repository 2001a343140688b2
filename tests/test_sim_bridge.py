"""Tests of the Duckietown simulator bridge (sim): client/server, labels, robustness, maps.

Run from the repo root with the main venv:  python -m pytest tests/test_sim_bridge.py
They need the simulator venv (`bash sim/setup.sh`); without it they skip, saying so.
"""
from __future__ import annotations

import ast
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from sim import client as simclient
from sim.client import INFO_KEYS, SimClient, SimError
from vitjax.classes import CLASS_ID, CLASS_NAMES

needs_sim = pytest.mark.skipif(not simclient.available(),
                               reason="simulator venv missing: run `bash sim/setup.sh`")
T = 0.585  # tile size, m
BG, YELLOW, WHITE, BOT, SIGN, DUCK = (CLASS_ID[n] for n in CLASS_NAMES[:6])


def project(meta, pose, point):
    """World point (x, y, z) -> (row, col) in the camera image of a robot at pose (x, z, angle).

    The camera model of gym-duckietown's _render_img: eye at camera height, look along
    (cos a, 0, -sin a), shift forward, tilt down, perspective with vertical fov; row 0 is the top.
    """
    cam, w, h = meta["camera"], meta["width"], meta["height"]
    x, z, a = pose
    f = np.array([math.cos(a), 0.0, -math.sin(a)])
    s = np.cross(f, [0.0, 1.0, 0.0])
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    d = np.asarray(point, float) - np.array([x, cam["height"], z])
    xc, yc, zc = d @ s, d @ u, -(d @ f) + cam["forward"]
    t = math.radians(cam["tilt_deg"])
    yc, zc = yc * math.cos(t) - zc * math.sin(t), yc * math.sin(t) + zc * math.cos(t)
    th = math.tan(math.radians(cam["fov_y_deg"]) / 2)
    return (1 - yc / -zc / th) / 2 * h, (1 + xc / -zc / (th * w / h)) / 2 * w


def alive(pid: int) -> bool:
    """True if pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def children(pid: int) -> list[int]:
    out = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat") as fh:
                    if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(p))
            except OSError:
                pass
    return out


def wait_gone(pids, timeout=3.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


@pytest.fixture(scope="module")
def obstacles():
    """One 640x480 server on our obstacle map, shared by the label tests."""
    if not simclient.available():
        pytest.skip("simulator venv missing: run `bash sim/setup.sh`")
    with SimClient(map_name="vitjax_obstacles") as sim:
        sim.reset(seed=0)
        yield sim


def show_only(sim, index):
    for o in sim.objects():
        sim.set_object(o["index"], visible=(o["index"] == index))


# ---- arguments and setup errors (no simulator needed) ------------------------------------------------


def test_server_class_names_are_vitjax_class_names():
    """The server (simulator venv: no vitjax) keeps its own copy of the classes; read it without importing the
    file (its imports belong to the other venv) and require the project's names in the project's order."""
    path = os.path.join(simclient.HERE, "labelpass.py")
    with open(path) as fh:
        tree = ast.parse(fh.read(), path)
    values = [ast.literal_eval(node.value) for node in tree.body if isinstance(node, ast.Assign)
              and any(isinstance(t, ast.Name) and t.id == "CLASSES" for t in node.targets)]
    assert values == [list(CLASS_NAMES)]
    assert simclient.CLASSES == list(CLASS_NAMES)
def test_missing_venv_is_a_one_line_error(monkeypatch, tmp_path):
    monkeypatch.setenv("VITJAX_SIM_VENV", str(tmp_path / "nope"))
    with pytest.raises(SimError, match="bash sim/setup.sh") as e:
        SimClient()
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kw", [{"width": 0}, {"height": 100000}, {"width": 64.5}, {"map_name": ""}])
def test_bad_arguments_fail_fast(kw):
    with pytest.raises(SimError) as e:
        SimClient(**kw)
    assert "\n" not in str(e.value)


@needs_sim
def test_unknown_map_is_a_one_line_error():
    with pytest.raises(SimError, match="unknown map") as e:
        SimClient(map_name="no_such_map_xyz", width=64, height=48)
    assert "\n" not in str(e.value)


@needs_sim
def test_map_from_a_yaml_path(tmp_path):
    """Any map file can be given by path; it need not be in sim/maps or the package."""
    src = os.path.join(os.path.dirname(simclient.__file__), "maps", "vitjax_loop.yaml")
    path = tmp_path / "my_own_map.yaml"
    path.write_text(open(src).read())
    with SimClient(map_name=str(path), width=64, height=48) as sim:
        assert sim.meta["map_name"] == "my_own_map" and sim.meta["grid"] == [7, 7]
        assert sim.reset(seed=0).shape == (48, 64, 3)


# ---- driving -----------------------------------------------------------------------------------------
@needs_sim
def test_reset_step_shapes_and_info():
    with SimClient(map_name="vitjax_loop", width=320, height=240) as sim:
        frame0 = frame = sim.reset(seed=3)
        assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
        frame, info = sim.step(0.2, 0.0)
        assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
        assert set(INFO_KEYS) <= set(info)
        assert info["step"] == 1 and info["on_road"] and not info["collision"] and not info["done"]
        assert set(info["lane"]) >= {"dist", "angle_rad"}
        labels = sim.labels()
        assert labels.shape == (240, 320) and labels.max() <= 6
        # reset(seed) depends on the seed only, not on what was rendered before (the server undoes
        # the simulator's history-dependent light position).
        sim.reset(seed=4)
        sim.step(0.2, 0.5)
        again = sim.reset(seed=3)
        assert np.array_equal(again, sim.reset(seed=3)) and np.array_equal(again, frame0)


@needs_sim
def test_a_step_without_the_camera_has_the_same_physics():
    """render=False (pose-reading drivers) skips only the camera: the same commands from the same pose give the
    same pose, speed, collision and clock, step by step, and no frame."""
    commands = [(0.3, 0.0)] * 20 + [(0.4, 2.0)] * 30 + [(0.2, -1.5)] * 30
    with SimClient(map_name="vitjax_obstacles", width=160, height=120) as sim:
        infos = {}
        for render in (True, False):
            sim.reset(seed=0, pose=(1.3 * T, 3.5 * T, -math.pi / 2))
            got = [sim.step(v, w, render=render) for v, w in commands]
            assert all((frame is None) != render for frame, _ in got)
            infos[render] = [{k: i[k] for k in ("pos", "angle", "speed", "collision", "on_road", "time", "lane")}
                             for _, i in got]
    assert infos[False] == infos[True]


@needs_sim
@pytest.mark.parametrize("name, pose", [
    ("outer", (1.3 * T, 3.5 * T, -math.pi / 2)),  # left column, heading south: counter-clockwise
    ("inner", (1.7 * T, 3.5 * T, math.pi / 2)),   # same road, other lane, heading north: clockwise
])
def test_both_directions_of_the_loop_are_drivable(name, pose):
    """A lane-pose P controller (omega = 10 dist + 4 angle; dist > 0 = right of centre) stays on."""
    with SimClient(map_name="vitjax_loop", width=80, height=60) as sim:
        sim.reset(seed=0)
        _, info = sim.set_pose(*pose)
        assert abs(info["lane"]["dist"]) < 0.01 and abs(info["lane"]["angle_rad"]) < 0.01
        tiles = set()
        for _ in range(150):
            _, info = sim.step(0.25, 10.0 * info["lane"]["dist"] + 4.0 * info["lane"]["angle_rad"])
            tiles.add(tuple(info["tile"]))
            assert info["on_road"] and not info["done"], info
        assert len(tiles) >= 2 and abs(info["lane"]["dist"]) < 0.1


@needs_sim
def test_set_pose_and_collision():
    with SimClient(map_name="vitjax_obstacles", width=64, height=48) as sim:
        sim.reset(seed=0)
        bot = next(o for o in sim.objects() if o["kind"] == "duckiebot")
        _, info = sim.set_pose(bot["x"], bot["z"] - 0.3, -math.pi / 2)
        assert not info["collision"] and info["pos"] == pytest.approx([bot["x"], bot["z"] - 0.3])
        _, info = sim.set_pose(bot["x"], bot["z"], -math.pi / 2)
        assert info["collision"]
        _, info = sim.set_pose(3.5 * T, 3.5 * T, 0.0)  # grass in the middle of the loop
        assert not info["on_road"] and info["lane"] is None


# ---- labels ------------------------------------------------------------------------------------------
@needs_sim
@pytest.mark.parametrize("kind, pose_of, height_frac", [
    ("duckie", lambda o: (o["x"] + 0.8 * T, 1.3 * T, math.pi), 0.5),        # duckie ahead on the road
    ("duckiebot", lambda o: (1.3 * T, o["z"] - 0.8 * T, -math.pi / 2), 0.5),  # duckiebot ahead
    ("sign_stop", lambda o: (o["x"] + 1.0 * T, 1.3 * T, math.pi), 0.85),    # sign beside the road
])
def test_object_class_at_its_projected_position(obstacles, kind, pose_of, height_frac):
    sim = obstacles
    obj = next(o for o in sim.objects() if o["kind"] == kind)
    show_only(sim, obj["index"])
    try:
        pose = pose_of(obj)
        sim.set_pose(*pose)
        labels = sim.labels()
        r, c = (int(round(v)) for v in project(sim.meta, pose, (obj["x"], height_frac * obj["height"],
                                                                 obj["z"])))
        assert 0 <= r < 480 and 0 <= c < 640
        win = labels[r - 3:r + 4, c - 3:c + 4]
        assert (win == obj["cls"]).mean() > 0.8, np.bincount(win.ravel(), minlength=7)
        others = {BOT, SIGN, DUCK} - {obj["cls"]}
        assert not np.isin(labels, list(others)).any()
        assert (labels == obj["cls"]).sum() > 300
    finally:
        for o in sim.objects():
            sim.set_object(o["index"], visible=True)


@needs_sim
def test_set_object_moves_what_labels_see(obstacles):
    sim = obstacles
    duck = next(o for o in sim.objects() if o["kind"] == "duckie")
    show_only(sim, duck["index"])
    try:
        pose = (5.5 * T, 1.3 * T, math.pi)
        sim.set_pose(*pose)
        far = (sim.labels() == DUCK).sum()
        sim.set_object(duck["index"], x=4.8 * T, z=1.3 * T)
        labels = sim.labels()
        r, c = (int(round(v)) for v in project(sim.meta, pose, (4.8 * T, 0.04, 1.3 * T)))
        assert labels[r, c] == DUCK and (labels == DUCK).sum() > 2 * far > 0
    finally:
        sim.set_object(duck["index"], x=duck["x"], z=duck["z"])
        for o in sim.objects():
            sim.set_object(o["index"], visible=True)


@needs_sim
def test_lane_classes_cover_rendered_lines(obstacles):
    sim = obstacles
    show_only(sim, -1)  # no objects: every yellow/white pixel below the horizon is a lane line
    try:
        frame, _ = sim.set_pose(4.5 * T, 1.3 * T, math.pi)  # top straight, outer lane, heading west
        labels = sim.labels()
    finally:
        for o in sim.objects():
            sim.set_object(o["index"], visible=True)
    rgb = frame.astype(int)
    lo, hi = rgb.min(-1), rgb.max(-1)
    below = np.zeros(labels.shape, bool)
    below[200:] = True  # well below the horizon (row ~130 at 480 px)
    yellowish = below & (rgb[..., 0] > 150) & (rgb[..., 1] > 130) & (rgb[..., 2] < 110)
    whitish = below & (lo > 170) & (hi - lo < 40)
    assert yellowish.sum() > 2000 and whitish.sum() > 5000
    assert (labels[yellowish] == YELLOW).mean() > 0.9
    assert (labels[whitish] == WHITE).mean() > 0.9
    # Background elsewhere: the sky and almost all non-line pixels below the horizon.
    assert (labels[:100] == BG).all()
    plain = below & ~yellowish & ~whitish
    assert (labels[plain] == BG).mean() > 0.93
    # And the classes present are exactly lanes + background.
    assert set(np.unique(labels)) == {BG, YELLOW, WHITE}


@needs_sim
def test_labels_do_not_change_the_camera_frame(obstacles):
    frame, _ = obstacles.set_pose(5.8 * T, 1.3 * T, math.pi)
    obstacles.labels()
    assert np.array_equal(obstacles.render(), frame)


@needs_sim
def test_domain_rand_segment_and_labels_work():
    """Both shimmed bugs: segment render with domain randomisation; labels still exact classes."""
    with SimClient(map_name="vitjax_obstacles", width=160, height=120, domain_rand=True, seed=1) as sim:
        sim.reset(seed=1)
        frame, info = sim.sample_pose(seed=5)
        assert info["on_road"] and abs(info["lane"]["dist"]) <= 0.05 + 1e-6
        seg = sim.render(segment=True)
        assert seg.shape == frame.shape
        labels = sim.labels()
        assert {YELLOW, WHITE} <= set(np.unique(labels)) <= set(range(6))


# ---- process robustness ------------------------------------------------------------------------------
@needs_sim
def test_killed_server_is_reported_within_a_second():
    sim = SimClient(map_name="vitjax_loop", width=64, height=48)
    try:
        sim.reset(seed=0)
        pid = sim.pid
        xvfb = children(pid)
        os.kill(pid, signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(SimError, match="died") as e:
            sim.step(0.1, 0.0)
        assert time.monotonic() - t0 < 1.0
        assert "\n" not in str(e.value)
        assert not wait_gone([pid] + xvfb)
    finally:
        sim.close()


@needs_sim
def test_no_orphans_after_close():
    with SimClient(map_name="vitjax_loop", width=64, height=48) as sim:
        sim.reset(seed=0)
        pids = [sim.pid] + children(sim.pid)
        assert len(pids) == 2  # server + its Xvfb
    assert not wait_gone(pids)
    sim.close()  # idempotent


@needs_sim
def test_no_orphans_when_the_client_process_is_killed():
    code = textwrap.dedent("""
        import os, sys
        from sim.client import SimClient
        sim = SimClient(map_name="vitjax_loop", width=64, height=48)
        sim.reset(seed=0)
        kids = [p for p in os.listdir("/proc") if p.isdigit() and os.path.exists(f"/proc/{p}/stat")
                and open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[1] == str(sim.pid)]
        print(sim.pid, *kids, flush=True)
        os.kill(os.getpid(), 9)  # no close(), no atexit: only the server's own watch can clean up
    """)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                         timeout=120)
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 2, out.stdout + out.stderr  # server + its Xvfb
    assert not wait_gone(pids)
