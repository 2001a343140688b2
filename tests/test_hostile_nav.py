"""Hostile inputs to the driving side: frames `nav.step` must refuse, and output paths the CLIs must refuse
before any work starts. Every refusal: exit 2, one line on stderr, no traceback, no file created or changed."""

import hashlib
import os

import cv2
import jax
import numpy as np
import pytest

from nav import evaluate as nav_evaluate, run as nav_run, show_attention
from nav.bench import cli as bench
from train import evaluate as train_evaluate
from vitjax import heads, nav, segmenter, vit

DATA = os.path.join(os.path.dirname(__file__), "..", "data", "duckietown_sim")
CLASSES = tuple(open(os.path.join(DATA, "class_names.txt")).read().split())


@pytest.fixture(scope="module")
def model():
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("mlp", len(CLASSES)))
    return segmenter.Segmenter(segmenter.init(jax.random.key(0), cfg), cfg, CLASSES, 32, {})


@pytest.fixture(scope="module")
def model_dir(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "model"
    segmenter.save(out, model.params, model.config, model.class_names, model.resolution, {})
    return out


def tree_digest(root):
    """{relative path: sha256} of every file under root (what must not change)."""
    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = os.path.join(dirpath, f)
            out[os.path.relpath(p, root)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
    return out


def refused(capsys, main, argv, message):
    """Run a CLI's main(argv) and assert the refusal contract."""
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's error() exits 2 itself
        code = e.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if not line.startswith("usage:") and line.strip()]
    assert len(lines) == 1 and message in lines[0], err


GOOD = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
BAD_FRAMES = {
    "float in [0, 1]": (GOOD / 255.0).astype(np.float32),
    "all NaN float": np.full((48, 64, 3), np.nan, np.float32),
    "float64": GOOD.astype(np.float64),
    "grey": GOOD[..., 0],
    "RGBA": np.concatenate([GOOD, GOOD[..., :1]], -1),
    "batched": GOOD[None],
    "empty": np.zeros((0, 64, 3), np.uint8),
    "int32": GOOD.astype(np.int32),
    "list": GOOD.tolist(),
}


@pytest.mark.parametrize("kind", sorted(BAD_FRAMES))
def test_step_refuses_what_a_camera_does_not_give(kind, model):
    pilot = nav.pilot(model, resolution=32)
    with pytest.raises(TypeError, match=r"nav.step takes a camera frame, \(H, W, 3\) uint8 RGB: frame "):
        nav.step(pilot, BAD_FRAMES[kind], nav.initial_state())
    with pytest.raises(TypeError, match="uint8 RGB"):  # the pure function too, when traced
        jax.jit(nav.segment_and_steer, static_argnums=3)(pilot.params, np.asarray(BAD_FRAMES[kind]) if kind != "list"
                                                         else np.zeros((4, 4)), nav.initial_state(), pilot.config)
    _, out = nav.step(pilot, GOOD, nav.initial_state())  # and a real frame still drives
    assert out["class_map"].shape == (4, 4)


def _frames_folder(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "000.png"), GOOD)
    return folder


def test_nav_run_refuses_bad_resolution_and_outputs_before_driving(capsys, model_dir, tmp_path):
    folder = _frames_folder(tmp_path)
    readonly = tmp_path / "readonly"
    readonly.mkdir()
    (tmp_path / "old.jsonl").write_text("kept\n")
    before = tree_digest(tmp_path)
    base = ["--run", str(model_dir), "--source", str(folder), "--rate", "50"]
    refused(capsys, nav_run.main, base + ["--resolution", "0"], "resolution must be a positive multiple of 8, got 0")
    refused(capsys, nav_run.main, base + ["--resolution", "36"], "got 36")
    refused(capsys, nav_run.main, base + ["--frames", "0"], "--frames must be at least 1, got 0")
    refused(capsys, nav_run.main, base + ["--commands", str(tmp_path / "missing" / "c.jsonl")],
            f"--commands {tmp_path / 'missing' / 'c.jsonl'}: no such directory")
    refused(capsys, nav_run.main, base + ["--record", str(tmp_path)], "is a directory")
    if os.geteuid() != 0:  # root writes through permissions, so this case needs an ordinary user
        readonly.chmod(0o500)
        refused(capsys, nav_run.main, base + ["--record", str(readonly / "v.mp4")], "is not writable")
        readonly.chmod(0o700)
    assert tree_digest(tmp_path) == before and not (tmp_path / "missing").exists()


def test_nav_run_outputs_never_replace_an_input_or_a_foreign_file(capsys, model_dir, tmp_path):
    """--record equal to a video --source, or inside the folder --source, and a --commands file that is not a
    command log are refused before the model loads; nothing changes."""
    folder = _frames_folder(tmp_path)
    video = tmp_path / "drive.mp4"
    video.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(32))  # an MP4 header: a video, but the input
    notes = tmp_path / "notes.jsonl"
    notes.write_text('{"experiment": 3}\n')
    before = tree_digest(tmp_path)
    refused(capsys, nav_run.main, ["--run", str(model_dir), "--source", str(video), "--record", str(video)],
            f"--record {video} is the input --source {video}; refusing to write over an input")
    refused(capsys, nav_run.main, ["--run", str(model_dir), "--source", str(folder), "--record",
                                   str(folder / "out.mp4")], f"lies inside the input --source {folder}")
    refused(capsys, nav_run.main, ["--run", str(model_dir), "--source", str(folder), "--commands", str(notes)],
            f"--commands {notes} is not a command log written by python -m nav.run; refusing to replace it")
    assert tree_digest(tmp_path) == before


def test_evaluation_clis_refuse_unwritable_outputs_first(capsys, model_dir, tmp_path):
    (tmp_path / "keep.txt").write_text("x")
    before = tree_digest(tmp_path)
    missing = tmp_path / "nope" / "out.json"
    refused(capsys, train_evaluate.main, ["--run", str(model_dir), "--data", DATA, "--resolution", "32",
                                          "--json", str(missing)], f"--json {missing}: no such directory")
    refused(capsys, nav_evaluate.main, ["--run", str(model_dir), "--scene", "lane", "--laps", "1",
                                        "--json", str(missing)], "no such directory")
    refused(capsys, nav_evaluate.main, ["--baseline", "hsv", "--scene", "lane", "--laps", "1",
                                        "--plot", str(tmp_path)], "--plot")
    refused(capsys, bench.main, ["--depths", "1", "--resolutions", "64", "--reps", "1", "--json", str(missing)],
            f"--json {missing}: no such directory")
    assert tree_digest(tmp_path) == before and not (tmp_path / "nope").exists()


def test_results_json_and_plot_replace_only_their_own_files(capsys, model_dir, tmp_path):
    """--json replaces only a results JSON the same command wrote, --plot only a PNG, and neither an input:
    a foreign file, the run's own model.json, or a non-PNG at --plot is refused before any work, unchanged."""
    foreign = tmp_path / "notes.json"
    foreign.write_text('{"command": "python -m nav.bench --reps 1", "mine": true}\n')
    text = tmp_path / "plot.png"
    text.write_text("not an image")
    before, model_before = tree_digest(tmp_path), tree_digest(model_dir)
    lane = ["--baseline", "hsv", "--scene", "lane", "--laps", "1"]
    refused(capsys, nav_evaluate.main, lane + ["--json", str(foreign)],
            f"--json {foreign} is not a result written by python -m nav.evaluate; refusing to replace it")
    refused(capsys, nav_evaluate.main, lane + ["--plot", str(text)],
            f"--plot {text} is not a PNG image; refusing to replace it")
    refused(capsys, nav_evaluate.main, ["--run", str(model_dir), "--scene", "lane", "--laps", "1",
                                        "--json", str(model_dir / "model.json")],
            f"--json {model_dir / 'model.json'} lies inside the input --run {model_dir}")
    refused(capsys, train_evaluate.main, ["--run", str(model_dir), "--data", DATA, "--resolution", "32",
                                          "--json", str(model_dir / "model.json")],
            f"--json {model_dir / 'model.json'} lies inside the input --run {model_dir}")
    refused(capsys, bench.main, ["--depths", "1", "--resolutions", "64", "--reps", "1", "--json", str(text)],
            f"--json {text} is not a result written by python -m nav.bench; refusing to replace it")
    assert tree_digest(tmp_path) == before and tree_digest(model_dir) == model_before


def test_show_attention_refuses_a_directory_as_out(capsys, tmp_path):
    config = vit.ViTConfig(depth=1)
    backbone = vit.save(tmp_path / "bb", vit.init(jax.random.key(0), config), config, {"file": "random"})
    cv2.imwrite(str(tmp_path / "f.png"), GOOD)
    before = tree_digest(tmp_path)
    refused(capsys, show_attention.main, ["--backbone", str(backbone), "--frame", str(tmp_path / "f.png"),
                                          "--resolution", "32", "--out", str(tmp_path / "bb")], "--out")
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("edit, says", [
    (lambda m: m.pop("class_names"), "field 'class_names' is missing or not a list of names (edited?)"),
    (lambda m: m.pop("resolution"), "field 'resolution' is None, not a positive int (edited?)"),
    (lambda m: m.update(resolution="32"), "field 'resolution' is '32', not a positive int (edited?)"),
    (lambda m: m.update(class_names=m["class_names"][:-1]), "6 class names for a head of 7 classes (edited?)"),
])
def test_a_model_json_lacking_or_mismatching_a_field_is_refused_in_one_line(capsys, model, tmp_path, edit, says):
    import json

    out = tmp_path / "model"
    segmenter.save(out, model.params, model.config, model.class_names, model.resolution, {})
    record = json.loads((out / "model.json").read_text())
    edit(record)
    (out / "model.json").write_text(json.dumps(record))
    folder = _frames_folder(tmp_path)
    before = tree_digest(tmp_path)
    refused(capsys, nav_run.main, ["--run", str(out), "--source", str(folder)], f"{out / 'model.json'}: {says}")
    with pytest.raises(segmenter.store.CheckpointFormatError, match="edited"):
        segmenter.load(out)
    assert tree_digest(tmp_path) == before
