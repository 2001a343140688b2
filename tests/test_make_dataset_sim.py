"""`python -m train.make_dataset sim`: deterministic for a seed, VOC layout, objects in view, one-line errors."""

import filecmp

import numpy as np
import pytest

from sim import client
from train import make_dataset
from train.datasets import voc_writer

pytestmark = pytest.mark.skipif(not client.available(), reason="simulator venv missing: bash sim/setup.sh")


def make(out, *extra):
    return make_dataset.main(["sim", "--out", str(out), "--n", "4", "--seed", "7", "--resolution", "96", *extra])


def test_deterministic_layout_and_labels(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert make(a) == 0 and make(b) == 0
    for split in voc_writer.SPLITS:
        for sub in ("JPEGImages", "SegmentationClass", "SegmentationClassPNG"):
            names = sorted(p.name for p in (a / split / sub).iterdir())
            assert names == sorted(p.name for p in (b / split / sub).iterdir())
            match, mismatch, errors = filecmp.cmpfiles(a / split / sub, b / split / sub, names, shallow=False)
            assert not mismatch and not errors, (split, sub, mismatch)
    labels = [np.load(p) for p in sorted(a.glob("*/SegmentationClass/*.npy"))]
    assert len(labels) == 4 and all(lb.shape == (96, 128) and lb.dtype == np.int8 for lb in labels)
    seen = set(np.unique(np.concatenate([lb.ravel() for lb in labels])))
    assert {0, 1, 2} <= seen and seen <= set(range(6))  # background and both lines; never hand
    # Obstacle-map frames are chosen to see objects (duckiebot, sign, duck).
    obstacle = [np.load(p) for p in sorted(a.glob("*/SegmentationClass/vitjax_obstacles_*.npy"))]
    assert obstacle and all(np.isin(lb, (3, 4, 5)).any() for lb in obstacle)
    assert (a / "contact_sheet.png").is_file() and (a / "dataset.json").is_file()


@pytest.mark.parametrize(
    "extra, fragment",
    [(["--maps", "no_such_map"], "unknown map 'no_such_map'"), (["--resolution", "100"], "multiple of 8")],
)
def test_bad_arguments_are_one_line(extra, fragment, tmp_path, capsys):
    out = tmp_path / "o"
    assert make(out, *extra) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err, err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_pose_spreads_mix_on_course_and_drifting_frames():
    from train.datasets import sim_dataset

    mix = sim_dataset.POSE_SPREADS["drift"]
    spreads = [sim_dataset.pose_spread(42, i) for i in range(2000)]
    assert spreads == [sim_dataset.pose_spread(42, i) for i in range(2000)]  # a function of (seed, index)
    assert spreads != [sim_dataset.pose_spread(43, i) for i in range(2000)]
    drifting = [s for s in spreads if s == mix[1][:2]]
    assert set(spreads) == {p[:2] for p in mix}
    assert abs(len(drifting) / len(spreads) - mix[1][2]) < 0.04
    assert mix[1][0] > 0.444 * 0.585 / 2  # drifting reaches past a line (the outer lane is 0.26 m wide)
    assert {sim_dataset.pose_spread(42, i, "lane") for i in range(100)} == {(0.08, 0.35)}  # the bundled set's


def test_hard_poses_approach_road_objects_and_dressed_objects_change_the_look(tmp_path):
    """--poses hard --dress-objects: deterministic; obstacle-map approach frames see a road object ahead; the
    record says how the frames were made."""
    import json

    from train.datasets import sim_dataset

    picks = [sim_dataset.is_approach(7, i, "hard") for i in range(400)]
    assert abs(sum(picks) / 400 - sim_dataset.APPROACH_SHARE) < 0.08 and not sim_dataset.is_approach(7, 0, "drift")
    a, b = tmp_path / "a", tmp_path / "b"
    assert make(a, "--poses", "hard", "--dress-objects", "--maps", "vitjax_obstacles") == 0
    assert make(b, "--poses", "hard", "--dress-objects", "--maps", "vitjax_obstacles") == 0
    for p in sorted(a.glob("*/SegmentationClass/*.npy")):
        assert (np.load(p) == np.load(b / p.relative_to(a))).all()
    info = json.loads((a / "dataset.json").read_text())
    assert info["poses"] == "hard" and info["dress_objects"] == sim_dataset.DRESS
    assert info["approach_pose"] == sim_dataset.APPROACH_POSE


def test_approach_pose_and_dressing_in_the_simulator():
    """An approach pose stands before a road object on a lane; dressing changes the object pixels (size, colour)
    and nothing else, and undressing gives the map's own look back exactly."""
    with client.SimClient("vitjax_obstacles", 160, 120) as sim:
        sim.reset(seed=0)
        road = [o for o in sim.objects() if o["on_road"] and o["static"]]
        assert {o["kind"] for o in road} == {"duckie", "duckiebot"}
        frame, info = sim.sample_approach(3)
        nearest = min(np.hypot(o["x"] - info["pos"][0], o["z"] - info["pos"][1]) for o in road)
        assert 0.15 < nearest < 1.35 and info["on_road"]
        plain, labels = sim.render(), sim.labels()
        objects = np.isin(labels, (3, 4, 5))
        sim.dress_objects(11, scale=0.0, tint=0.5)  # colour only: the labels stay
        tinted = sim.render()
        assert (sim.labels() == labels).all()
        diff = np.abs(tinted.astype(int) - plain)
        assert diff[objects].mean() > 3 and diff[~objects].mean() < 0.05
        sim.dress_objects(11, scale=0.25, tint=0.0)  # size only: the object's pixels change
        assert (sim.labels() != labels).any()
        sim.dress_objects(None)
        assert (sim.render() == plain).all() and (sim.labels() == labels).all()
