"""Hostile but ordinary use of `python -m train.pretrain`: bad frames, an --out inside them, two processes on one
--out, a config.json edited, damaged or of another command on --resume, a directory that is no pretraining run.

Every refusal is asserted as a user sees it: exit code 2, exactly one line on stderr (the whole stderr, file
descriptor 2 included: the video decoders print there from C), no traceback, and every file that was there before
unchanged (a hash of the tree before and after). One tiny finished run (1 block, 32/16 px crops, one step) is
shared by the module: it is the winner of two processes started together on the same --out.

SIGKILL (--kill-at-step) and --resume ending with exactly the weights of an uninterrupted run are
tests/test_pretrain.py's test_kill_and_resume_equals_uninterrupted (and its iBOT twin); not repeated here.
"""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from train import run_config
from train.pretrain import cli as pretrain
from train.pretrain import config as pretrain_config

ROOT = Path(__file__).resolve().parents[1]
FRAMES = ROOT / "data" / "duckietown_sim" / "train" / "JPEGImages"
# --preset cpu shrunk to one step of 2 images: 1 block, 32 px global and 16 px local crops, a 64-wide head
TINY = ["--init", "random", "--preset", "cpu", "--blocks", "1", "--global-size", "32", "--local-size", "16",
        "--local-crops-number", "2", "--batch-size", "2", "--epochs", "1", "--epoch-size", "2", "--warmup-epochs",
        "0", "--out-dim", "64", "--head-hidden", "32", "--bottleneck", "16", "--workers", "1"]
ERROR = "train.pretrain: error: "
EDITED = "(edited? --resume continues a run as it was started)"


@pytest.fixture(scope="module")
def env():
    """The processes share XLA's persistent cache (tests/conftest.py), so only the first one compiles."""
    return dict(os.environ, JAX_PLATFORMS="cpu", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


def _argv(*args):
    return [sys.executable, "-m", "train.pretrain", *map(str, args)]


def _tree(path) -> dict:
    """{relative path: sha256} of every file under `path`."""
    path = Path(path)
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def _one_line(returncode, stderr, message):
    """Exit 2 and the whole stderr exactly `ERROR + message`: one line, no traceback, no decoder noise."""
    assert returncode == 2, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    assert [line for line in stderr.splitlines() if line.strip()] == [ERROR + message]


def _refused(capfd, argv, message):
    """train.pretrain in this process, refused with exactly `message` (fd 2 captured, C output included)."""
    capfd.readouterr()
    code = pretrain.main([str(a) for a in argv])
    captured = capfd.readouterr()
    _one_line(code, captured.err, message)
    assert captured.out == ""


@pytest.fixture(scope="module")
def race(env, tmp_path_factory):
    """Two train.pretrain processes started together on one --out (seeds 0 and 1): [(popen, stdout, stderr)]."""
    out = tmp_path_factory.mktemp("race") / "run"
    procs = [subprocess.Popen(_argv("--frames", FRAMES, "--out", out, *TINY, "--seed", seed), cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for seed in (0, 1)]
    return out, [(p, *p.communicate(timeout=600)) for p in procs]


@pytest.fixture(scope="module")
def finished(race):
    """The race's finished run (config.json with its "started_with" copy)."""
    out, results = race
    assert sorted(p.returncode for p, _, _ in results) == [0, 2], [(p.returncode, e[-2000:]) for p, _, e in results]
    return out


# ---- one process per --out ---------------------------------------------------------------------------------


def test_two_runs_started_together_one_trains_the_other_is_refused(race):
    out, results = race
    codes = [p.returncode for p, _, _ in results]
    assert sorted(codes) == [0, 2], [(p.returncode, err[-2000:]) for p, _, err in results]
    winner = codes.index(0)
    loser = results[1 - winner]
    busy = f"{out} is in use by another train.pretrain (pid {results[winner][0].pid}); wait for it to end or stop it"
    held = f"--out {out} already holds a run; pass --resume to continue it or choose another --out; refusing to " \
           "replace it"
    lines = [line for line in loser[2].splitlines() if line.strip()]
    assert lines in ([ERROR + busy], [ERROR + held]), lines  # busy while it lives; held once it wrote config.json
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == config["started_with"]["seed"] == winner  # the settings of the run that trained
    assert [json.loads(x)["epoch"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1]


def _wait_until_settled(proc, out, timeout=180):
    """Until `out` holds config.json and its files stopped changing (the holder is in its long first epoch)."""
    deadline, last = time.monotonic() + timeout, None
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        now = _tree(out) if (out / "config.json").is_file() else None
        if now is not None and now == last:
            return now
        last = now
        time.sleep(0.7)
    raise AssertionError(f"{out} never settled")


def test_a_live_run_refuses_a_second_run_and_a_resume_and_a_sigkill_frees_it(env, tmp_path, capfd):
    many = tmp_path / "many"  # 10,000 frames: an epoch of 5,000 steps, so the holder is still in it
    many.mkdir()
    png = cv2.imencode(".png", np.random.default_rng(0).integers(0, 256, (40, 40, 3), np.uint8))[1].tobytes()
    for i in range(10_000):
        (many / f"{i:05d}.png").write_bytes(png)
    out = tmp_path / "held"
    holder = subprocess.Popen(_argv("--frames", many, "--out", out, *TINY, "--epoch-size", 10_000), cwd=ROOT,
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        before = _wait_until_settled(holder, out)
        _refused(capfd, ["--out", out, "--resume"],
                 f"{out} is in use by another train.pretrain (pid {holder.pid}); wait for it to end or stop it")
        _refused(capfd, ["--frames", many, "--out", out, *TINY, "--seed", 1],
                 f"--out {out} already holds a run; pass --resume to continue it or choose another --out; refusing "
                 "to replace it")
        assert holder.poll() is None and _tree(out) == before
    finally:
        holder.kill()  # SIGKILL: no handler runs, the kernel closes the holder's files and drops its lock
        holder.communicate()
    assert holder.returncode == -9
    # the lock went with its holder: the next resume gets past it at once (and stops at the flag it refuses)
    _refused(capfd, ["--out", out, "--resume", "--epochs", 3],
             f"--resume takes its settings from {out / 'config.json'}; do not pass --epochs")
    assert _tree(out) == before


# ---- --frames with nothing to learn from --------------------------------------------------------------------


def _folder(path: Path, files: dict) -> Path:
    path.mkdir()
    for name, data in files.items():
        (path / name).write_bytes(data)
    return path


def _video(path: Path, fourcc: str) -> bytes:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, (32, 32))
    for i in range(20):
        writer.write(np.full((32, 32, 3), 10 * i, np.uint8))
    writer.release()
    data = path.read_bytes()
    path.unlink()
    return data


NO_IMAGES = "no images (.jpg, .jpeg, .png, .bmp) or videos in the folder"


@pytest.mark.parametrize("case", ["empty", "text files", "a text file named .jpg", "a truncated .jpg",
                                  "a truncated .mp4", "a truncated .avi"])
def test_frames_with_nothing_to_learn_from_are_one_line(case, tmp_path, capfd):
    if case in ("empty", "text files"):
        frames = _folder(tmp_path / "frames", {} if case == "empty" else {"notes.txt": b"hi", "poses.csv": b"1,2"})
        message = f"--frames {frames}: {NO_IMAGES}"
    elif case == "a text file named .jpg":
        frames = _folder(tmp_path / "frames", {"0001.jpg": b"not a jpeg"})
        message = (f"--frames: cannot read image {frames / '0001.jpg'} (damaged or not an image): not an image "
                   "OpenCV can decode (it starts with 6e 6f 74 20 61 20 6a 70)")
    elif case == "a truncated .jpg":  # OpenCV's imread would give a grey-filled frame and libjpeg a warning line
        ok, jpeg = cv2.imencode(".jpg", np.full((32, 32, 3), 90, np.uint8))
        frames = _folder(tmp_path / "frames", {"0001.jpg": jpeg.tobytes()[:200]})
        message = (f"--frames: cannot read image {frames / '0001.jpg'} (damaged or not an image): truncated JPEG: "
                   "it ends before its end-of-image marker (FF D9), cut short or still being written")
    else:  # a video cut short: FFmpeg ("moov atom not found") or the AVI reader ("Unexpected element") print in C
        suffix, fourcc = (".mp4", "mp4v") if case.endswith(".mp4") else (".avi", "MJPG")
        data = _video(tmp_path / f"whole{suffix}", fourcc)
        frames = _folder(tmp_path / "frames", {f"drive{suffix}": data[: len(data) // 2]})
        message = f"--frames: cannot open video {frames / f'drive{suffix}'}"
    before = _tree(frames)
    _refused(capfd, ["--frames", frames, "--out", tmp_path / "run", *TINY], message)
    assert _tree(frames) == before and not (tmp_path / "run").exists()  # a refused run leaves nothing behind


def test_a_single_corrupt_video_file_is_one_line(env, tmp_path):
    """In a process of its own: FFmpeg's log goes straight to file descriptor 2, beside the refusal."""
    video = tmp_path / "drive.mp4"
    video.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, np.uint8).tobytes())
    before = _tree(tmp_path)
    proc = subprocess.run(_argv("--frames", video, "--out", tmp_path / "run", *TINY), cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    _one_line(proc.returncode, proc.stderr, f"--frames: cannot open video {video}")
    assert _tree(tmp_path) == before and not (tmp_path / "run").exists()


def test_out_inside_frames_is_refused_also_through_a_link(tmp_path, capfd):
    frames = _folder(tmp_path / "frames", {p.name: p.read_bytes() for p in sorted(FRAMES.iterdir())[:4]})
    (tmp_path / "link").symlink_to(frames)
    before = _tree(frames)
    for out in (frames / "run", tmp_path / "link" / "run"):
        _refused(capfd, ["--frames", frames, "--out", out, *TINY],
                 f"--out {out} lies inside the input --frames {frames}; write it elsewhere")
    assert _tree(frames) == before and sorted(p.name for p in frames.iterdir()) == sorted(before)


# ---- --resume: the run as it was started --------------------------------------------------------------------


@pytest.mark.parametrize("edit, message", [
    ({"seed": 7}, "field 'seed' is 7, but the run was started with {seed}"),
    ({"lr": 0.001}, "field 'lr' is 0.001, but the run was started with 0.0005"),
    ({"epochs": 2}, "field 'epochs' is 2, but the run was started with 1"),
    ({"global_crops_scale": [0.3, 1.0]}, "field 'global_crops_scale' is [0.3, 1.0], but the run was started with "
                                         "[0.4, 1.0]"),
    ({"bf16": True}, "field 'bf16' is True, but the run was started with False"),
    ({"init": "runs/other/backbone"}, "field 'init' is 'runs/other/backbone', but the run was started with "
                                      "'random'"),
])
def test_resume_refuses_a_setting_edited_since_the_run_started(finished, capfd, edit, message):
    path = finished / "config.json"
    text = path.read_text()
    saved = json.loads(text)
    try:
        path.write_text(json.dumps(saved | edit, indent=2))
        before = _tree(finished)
        _refused(capfd, ["--out", finished, "--resume"], f"{path}: {message.format(seed=saved['seed'])} {EDITED}")
        assert _tree(finished) == before
    finally:
        path.write_text(text)


@pytest.mark.parametrize("record, message", [
    ([1, 2], "field 'started_with' is [1, 2], not an object (edited?)"),
    ("drop seed", "field 'started_with.seed' is missing (edited?)"),
])
def test_resume_refuses_a_damaged_started_with_record(finished, capfd, record, message):
    path = finished / "config.json"
    text = path.read_text()
    saved = json.loads(text)
    if record == "drop seed":
        record = {k: v for k, v in saved["started_with"].items() if k != "seed"}
    try:
        path.write_text(json.dumps(saved | {"started_with": record}))
        before = _tree(finished)
        _refused(capfd, ["--out", finished, "--resume"], f"{path}: {message}")
        assert _tree(finished) == before
    finally:
        path.write_text(text)


def _resolve(*argv):
    return pretrain_config.resolve(pretrain_config.parser("doc").parse_args([str(a) for a in argv]))


def test_resumable_settings_may_change_and_a_run_from_before_the_record_resumes_as_it_did(finished, tmp_path,
                                                                                          capfd):
    run = tmp_path / "copy"
    shutil.copytree(finished, run)
    path = run / "config.json"
    saved = json.loads(path.read_text())
    assert set(saved["started_with"]) == set(pretrain_config.SCHEMA.settings) - {"frames", "video_every", "workers"}
    moved = {"frames": str(tmp_path / "moved"), "video_every": 5, "workers": 2}  # where the data lives, threads
    path.write_text(json.dumps(saved | moved))
    cfg = _resolve("--out", run, "--resume", "--workers", 1)
    assert (cfg.frames, cfg.video_every, cfg.workers) == (moved["frames"], 5, 1)
    # a run written before "started_with": nothing to compare, an edited seed is taken as today
    old = {k: v for k, v in saved.items() if k != "started_with"}
    path.write_text(json.dumps(old | {"seed": saved["seed"] + 1}))
    assert _resolve("--out", run, "--resume").seed == saved["seed"] + 1
    path.write_text(json.dumps(old))  # and it trains to the end as before (finished: exports again)
    capfd.readouterr()
    assert pretrain.main(["--out", str(run), "--resume"]) == 0, capfd.readouterr().err[-3000:]
    assert json.loads(path.read_text()) == old  # --resume writes no config.json


def test_resume_of_a_directory_that_is_not_a_pretraining_run(finished, tmp_path, capfd):
    trained = tmp_path / "segmentation"  # a train.run run's config.json
    cfg = run_config.resolve(run_config.parser("doc").parse_args(
        ["--data", "data/duckietown_sim", "--init", "random", "--preset", "cpu", "--out", str(trained)]))
    run_config.write(cfg, {"model": {"init": "random"}, "versions": {}})
    notes = _folder(tmp_path / "notes", {"notes.txt": b"mine"})
    (tmp_path / "file").write_text("a file")
    before = _tree(tmp_path)
    _refused(capfd, ["--out", trained, "--resume"],
             f"--resume: {trained / 'config.json'} is not a train.pretrain run's config.json (no field 'frames'; "
             "fields 'data', 'out', 'phase' and 8 more; it is train.run's: resume it with python -m train.run)")
    for other in (notes, tmp_path / "file", tmp_path / "missing", finished / "backbone"):
        _refused(capfd, ["--out", other, "--resume"],
                 f"--resume: {other / 'config.json'} does not exist (nothing to resume)")
    assert _tree(tmp_path) == before and not (tmp_path / "missing").exists()


def test_a_truncated_or_non_finite_config_json_is_refused_naming_it(finished, capfd):
    path = finished / "config.json"
    text = path.read_text()
    half = text[: len(text) // 2]
    try:
        json.loads(half)
    except json.JSONDecodeError as e:
        where = f"{e.msg} at line {e.lineno} column {e.colno}"
    lr = '"lr": 0.0005,'
    assert text.count(lr) == 2  # the settings and the started_with copy
    cases = [
        (half, f"{path} is not valid JSON (truncated or edited?): {where}"),
        ("", f"{path} is not valid JSON (truncated or edited?): Expecting value at line 1 column 1"),
        (text.replace(lr, '"lr": NaN,', 1), f"{path}: field 'lr' is nan, not a finite number (edited?)"),
        (text.replace(lr, '"lr": Infinity,', 1), f"{path}: field 'lr' is inf, not a finite number (edited?)"),
        (text.replace(lr, '"lr": nan,', 1),  # not JSON at all (JSON spells it NaN)
         f"{path} is not valid JSON (truncated or edited?): Expecting value at line "
         f"{text[: text.index(lr)].count(chr(10)) + 1} column 9"),
        ('"lr": NaN,'.join(text.rsplit(lr, 1)),  # NaN in the started_with copy only
         f"{path}: field 'lr' is 0.0005, but the run was started with nan {EDITED}"),
    ]
    try:
        for edited, message in cases:
            path.write_text(edited)
            before = _tree(finished)
            _refused(capfd, ["--out", finished, "--resume"], message)
            assert _tree(finished) == before
    finally:
        path.write_text(text)
