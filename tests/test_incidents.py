"""Incident reports (nav/closedloop/incidents.py): the cause rules on windows whose answer is known, a scripted
crash into a duckie through the real harness (one strip, its cause), and nav.evaluate --incidents writing its
directory under the overwrite rule.

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_incidents.py
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from nav.closedloop import harness as ev
from nav.closedloop import incidents
from nav.closedloop import infractions as inf
from nav.closedloop.privileged import PrivilegedPolicy, observe
from sim import client as simclient
from vitjax.classes import CLASS_ID

ROOT = Path(__file__).resolve().parents[1]
needs_sim = pytest.mark.skipif(not simclient.available(), reason="simulator venv missing: run `bash sim/setup.sh`")
DUCK, YELLOW = CLASS_ID["duck"], CLASS_ID["yellow-lane"]


def _window(class_map=None, truth=None, hold=1, energies=(0.2, 0.6), omega=1.0, n=60):
    """n moments of 1/30 s ending at t = 10 s, all alike."""
    return [incidents.Moment(10.0 - (n - 1 - k) / 30, None, class_map, truth, energies, (0.22, omega), hold,
                             (0.0, 0.0, 0.0)) for k in range(n)]


def _duck_ahead(seen_as):
    truth = np.zeros((15, 20), np.uint8)
    truth[8:14, 8:12] = DUCK  # a duck in the lower middle of the view
    class_map = np.where(truth == DUCK, seen_as, 0).astype(np.int32)
    return class_map, truth


COLLISION = {"kind": "major", "reason": "collision", "t": 10.0, "x": 0.0, "z": 0.0}


def test_causes_on_known_windows():
    seen = _duck_ahead(DUCK)
    assert incidents.classify(COLLISION, _window(*seen), placed_t=9.5) == ("harness", "placed 0.50 s before")
    cause, detail = incidents.classify(COLLISION, _window(*_duck_ahead(YELLOW)), placed_t=0.0)
    assert cause == "perception" and detail == "recall 0.00 of 720 true patches; mostly called yellow-lane"
    assert incidents.classify(COLLISION, _window(*seen, hold=4), 0.0) == ("dynamics/latency", "commands held 4 frames")
    cause, detail = incidents.classify(COLLISION, _window(*seen, energies=(0.5, 0.55)), 0.0)
    assert cause == "control" and detail.startswith("steering cancelled")
    cause, detail = incidents.classify(COLLISION, _window(*seen, omega=0.3), 0.0)
    assert (cause, detail) == ("control", "seen, steered too late or too little (max |omega| 0.30)")
    # no class map (privileged, HSV, dt-core): never judged on perception
    assert incidents.classify(COLLISION, _window(), 0.0) == ("control", "no class map to judge perception by; "
                                                              "max |omega| 1.00")
    # a line excursion is judged on the lines, not on the duck
    line = dict(COLLISION, kind="minor", reason="line")
    lines = np.zeros((15, 20), np.uint8)
    lines[10:, :3] = YELLOW
    assert incidents.classify(line, _window(np.zeros((15, 20), np.int32), lines), 0.0)[0] == "perception"


def test_owner_accepts_an_earlier_report_only(tmp_path):
    (tmp_path / "empty").mkdir()
    assert incidents.owner(tmp_path / "empty") is None
    ours = tmp_path / "ours"
    ours.mkdir()
    (ours / "000_outer_major_collision.png").write_bytes(b"png")
    (ours / "incidents.json").write_text(json.dumps({"format": incidents.FORMAT, "incidents": [
        {"png": "000_outer_major_collision.png"}]}))
    assert incidents.owner(ours) is None
    (ours / "notes.txt").write_text("mine")
    assert incidents.owner(ours) == "holds files an incidents directory does not have (notes.txt)"
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "photo.png").write_bytes(b"png")
    assert incidents.owner(tmp_path / "foreign") == "is not an incidents directory (no incidents.json of one)"


def test_an_excursion_that_ends_in_a_major_is_no_incident():
    """The harness cancels a line excursion's minor when it ends in a major (one infraction, the major): so does
    the report."""
    recorder = incidents.Recorder(30.0)
    recorder.frame(9.9, None, {"pos": [0.0, 0.0], "angle": 0.0})
    line = {"kind": "minor", "reason": "line", "t": 9.9, "x": 0.0, "z": 0.0}
    recorder.charged(line, "outer")
    assert [i["event"] for i in recorder.incidents] == [line]
    line["cancelled"] = True  # what harness.Episode.recover does
    recorder.charged(dict(COLLISION), "outer")
    assert [i["event"]["reason"] for i in recorder.incidents] == ["collision"]


def test_a_strip_near_the_map_edge_has_the_same_shape():
    """The close-up of an event at the map's corner is cut short by the render's edge: padded, not a crash."""
    frame = np.full((120, 160, 3), 90, np.uint8)
    moments = [incidents.Moment(10.0 - k / 30, frame, None, None, (None, None), (0.22, 0.0), 1, (0.05, 0.05, 0.0))
               for k in range(60)][::-1]
    top_down = np.full((600, 800, 3), 60, np.uint8)
    shapes = set()
    for x, z in ((0.05, 0.05), (2.0, 2.0), (4.0, 0.1)):
        event = dict(COLLISION, x=x, z=z)
        image = incidents.strip({"moments": moments, "event": event, "direction": "outer", "cause": "control",
                                 "detail": "-"}, top_down, (7, 7), 0.585, None)
        shapes.add(image.shape)
    assert shapes == {(18 + 2 * 120 + 120, 6 * 160 + 2 * 120 + 120, 3)}


class LaneOnly(PrivilegedPolicy):
    """The yardstick told of no obstacle (it drives into whatever is in its lane), with a class map of
    background only: what a segmenter that misses the duck would give."""

    reads_camera = True

    def __call__(self, frame=None):
        v, omega, _ = super().__call__(frame)
        return v, omega, {"class_map": np.zeros((15, 20), np.int32), "left_energy": 0.0, "right_energy": 0.0}


@needs_sim
def test_a_scripted_crash_into_a_duckie_gives_one_strip_and_its_cause(tmp_path):
    track = inf.Track.from_map(ev.map_path("vitjax_loop"))
    spec = yaml.safe_load(open(ev.map_path("vitjax_loop")))
    x, z, _ = track.lane_pose(ev.first_straight(track) + 1.0, +1)  # 1 m ahead of the start, in the lane
    spec["objects"] = {"duckie_ahead": {"kind": "duckie", "pos": [x / track.tile_size, z / track.tile_size],
                                        "rotate": 0, "height": 0.08, "static": True}}
    path = tmp_path / "duckie_ahead.yaml"
    path.write_text(yaml.safe_dump(spec))
    with simclient.SimClient(str(path), 160, 120) as sim:
        recorder = incidents.Recorder(30.0, sim)
        run = ev.drive(sim, LaneOnly(track), track, +1, 1, scene="obstacles", observe=observe, latency_frames=1,
                       max_seconds=12.0, recorder=recorder)
        top_down = sim.top_down()
    (crash,) = [e for e in run["events"] if e["reason"] == "collision"]
    (incident,) = run["incidents"]
    assert incident["event"] == crash and incident["direction"] == "outer"
    assert incident["cause"] == "perception" and incident["detail"].endswith("mostly called _background_")
    assert len(incident["moments"]) == 60 and incident["moments"][-1].t == pytest.approx(crash["t"])
    out = tmp_path / "report"
    out.mkdir()
    incidents.write(out, run["incidents"], top_down, track.grid, track.tile_size, track, {"command": "test"})
    assert sorted(p.name for p in out.iterdir()) == ["000_outer_major_collision.png", "incidents.json"]
    doc = json.loads((out / "incidents.json").read_text())
    assert doc["causes"] == {"perception": 1, "control": 0, "dynamics/latency": 0, "harness": 0}
    assert doc["incidents"][0]["event"] == crash and doc["incidents"][0]["png"] == "000_outer_major_collision.png"
    strip = cv2.imread(str(out / "000_outer_major_collision.png"))
    assert strip.shape == (18 + 2 * 120 + 120, 6 * 160 + 2 * 120 + 120, 3)  # title; frames, truth, signals; map


@needs_sim
def test_nav_evaluate_writes_the_incidents_and_their_causes(tmp_path):
    """The yardstick 7 cm towards the white line: minors on the first straight, each a strip with a cause; the
    results JSON carries the counts. A second run replaces the report; a foreign folder is refused."""
    out, results = tmp_path / "incidents", tmp_path / "eval.json"
    argv = [sys.executable, "-m", "nav.evaluate", "--baseline", "privileged", "--offset", "0.07", "--outer", "1",
            "--max-seconds", "8", "--sim-resolution", "160x120", "--latency-frames", "1", "--incidents", str(out),
            "--json", str(results)]
    for _ in range(2):
        proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads((out / "incidents.json").read_text())
    assert doc["format"] == incidents.FORMAT and doc["command"].startswith("python -m nav.evaluate")
    assert len(doc["incidents"]) >= 1 and all(i["event"]["kind"] == "minor" for i in doc["incidents"])
    assert sorted(p.name for p in out.iterdir()) == sorted(["incidents.json"] + [i["png"] for i in doc["incidents"]])
    result = json.loads(results.read_text())
    assert result["incident_causes"] == doc["causes"]
    assert len(doc["incidents"]) == sum(r["minor"] + r["major"] for r in result["runs"])  # one per charged one
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "cat.png").write_bytes(b"mine")
    proc = subprocess.run(argv[:-4] + ["--incidents", str(foreign)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and proc.stderr.splitlines() == [
        f"evaluate: error: --incidents {foreign} is not an incidents directory (no incidents.json of one); "
        "refusing to replace it"]
    assert (foreign / "cat.png").read_bytes() == b"mine"
