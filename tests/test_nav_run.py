"""`python -m nav.run` on a folder of frames and a video file: commands logged, overlay video written,
(0, 0) last; bad sources are one-line errors."""

import json

import cv2
import jax
import numpy as np
import pytest

from nav import run as nav_run
from vitjax import heads, segmenter, vit


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("mlp", 7))
    key = jax.random.key(0)
    params = {"backbone": vit.init(key, cfg.backbone), "head": heads.init(jax.random.fold_in(key, 1), cfg.head)}
    out = tmp_path_factory.mktemp("run") / "model"
    segmenter.save(out, params, cfg, tuple(f"c{i}" for i in range(7)), 32, {})
    return out


def frames(n=3):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(n)]


def test_folder_source(model_dir, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames()):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    log, video = tmp_path / "commands.jsonl", tmp_path / "drive.mp4"
    code = nav_run.main(["--run", str(model_dir), "--source", str(folder), "--rate", "50", "--commands", str(log),
                         "--record", str(video)])
    assert code == 0
    runs = [line for line in capsys.readouterr().err.splitlines() if line.startswith("nav.run: runs ")]
    assert len(runs) == 1 and "the fastest here" in runs[0]  # auto: timed (or read from this machine's cache)
    commands = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(commands) == 4 and (commands[-1]["v"], commands[-1]["omega"]) == (0.0, 0.0)
    assert all(c["v"] in (0.0, pytest.approx(0.22)) and np.isfinite(c["omega"]) for c in commands[:3])  # 0: hand stop
    cap = cv2.VideoCapture(str(video))
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 3


def test_ground_form_drives_a_folder_with_its_state(model_dir, tmp_path):
    """--form ground: the same loop, the controller's state a vector moved at the loop rate; commands logged."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames(4)):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    log = tmp_path / "commands.jsonl"
    code = nav_run.main(["--run", str(model_dir), "--source", str(folder), "--rate", "50", "--commands", str(log),
                         "--task", "obstacles", "--form", "ground"])
    assert code == 0
    commands = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(commands) == 5 and (commands[-1]["v"], commands[-1]["omega"]) == (0.0, 0.0)
    assert all(0.0 <= c["v"] <= 0.22 + 1e-6 and np.isfinite(c["omega"]) for c in commands[:4])


def test_video_source(model_dir, tmp_path):
    video = tmp_path / "in.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48))
    for f in frames(10):
        writer.write(f)
    writer.release()
    log = tmp_path / "commands.jsonl"
    assert nav_run.main(["--run", str(model_dir), "--source", str(video), "--rate", "60", "--commands", str(log)]) == 0
    commands = [json.loads(line) for line in log.read_text().splitlines()]
    assert 2 <= len(commands) and (commands[-1]["v"], commands[-1]["omega"]) == (0.0, 0.0)


@pytest.mark.parametrize("source, fragment", [("nowhere.mp4", "is not sim[:MAP], a camera index"),
                                              ("__empty__", "no images")])
def test_bad_source(model_dir, tmp_path, capsys, source, fragment):
    if source == "__empty__":
        (tmp_path / "empty").mkdir()
        source = str(tmp_path / "empty")
    assert nav_run.main(["--run", str(model_dir), "--source", source]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err


def test_missing_model(tmp_path, capsys):
    assert nav_run.main(["--run", str(tmp_path), "--source", "0"]) == 2
    assert "holds no trained model" in capsys.readouterr().err

