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
