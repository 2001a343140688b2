"""Hostile inputs to the driving side's CLIs, part two: an image path OpenCV cannot write, a model whose orbax data
is damaged, a truncated JPEG/PNG frame, and float flags that are inf, nan or out of range. Every refusal: exit 2,
exactly one line on stderr (nothing from a third-party library: OpenCV's codecs, tensorstore, asyncio), no file
created or changed. A bad frame of a folder source while driving is a lost camera: the wheels stop, the run goes on.

The in-process cases read stderr at the file-descriptor level (capfd), where libjpeg and libpng write; the damaged
model runs each CLI as a real process, since its noise came at interpreter exit."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from nav import evaluate as nav_evaluate, run as nav_run, show_attention
from nav.bench import cli as bench, profile_step
from nav.robot import frame_sources
from vitjax import heads, segmenter, vit

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "duckietown_sim"
CLASSES = tuple((DATA / "class_names.txt").read_text().split())
FRAME = ROOT / "nav" / "assets" / "duckietown_frame.jpg"
GOOD = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def tree_digest(root):
    """{relative path: sha256} of every file under root (what must not change)."""
    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = os.path.join(dirpath, f)
            out[os.path.relpath(p, root)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
    return out


def refused(capfd, main, argv, line):
    """main(argv) exits 2 and stderr, read at the fd level, is exactly `line`."""
    try:
        code = main(argv)
    except SystemExit as e:  # a parser's error() exits itself
        code = e.code
    err = capfd.readouterr().err
    assert code == 2, err
    assert err.splitlines() == [line], err


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("mlp", len(CLASSES)))
    out = tmp_path_factory.mktemp("run") / "model"
    segmenter.save(out, segmenter.init(jax.random.key(0), cfg), cfg, CLASSES, 32, {})
    return out


@pytest.fixture(scope="module")
def backbone(tmp_path_factory):
    config = vit.ViTConfig(depth=1)
    out = tmp_path_factory.mktemp("bb") / "backbone"
    return vit.save(out, vit.init(jax.random.key(0), config), config, {"file": "random"})


def _half(path: Path, to: Path) -> Path:
    data = path.read_bytes()
    to.write_bytes(data[: len(data) // 2])
    return to


# ---- 1. show_attention --out: a path OpenCV cannot write is refused before anything loads or runs ----

@pytest.mark.parametrize("out, says", [
    ("att", "--out {out}: no file extension; OpenCV picks the image format from it (.png, .jpg, ...)"),
    ("att.xyz", "--out {out}: OpenCV cannot write '.xyz' images (use .png, .jpg, ...)"),
    ("new/deeper/att.xyz", "--out {out}: OpenCV cannot write '.xyz' images (use .png, .jpg, ...)"),
    ("sub", "--out {out}: is a directory"),
    ("sub.png", "--out {out}: is a directory"),
    ("notes.txt/att.png", "--out {out}: {tmp}/notes.txt is not a directory"),
], ids=["no extension", ".xyz", ".xyz in missing folders", "a directory", "a directory named .png", "under a file"])
def test_show_attention_refuses_an_out_opencv_cannot_write(capfd, backbone, tmp_path, out, says):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub.png").mkdir()
    (tmp_path / "notes.txt").write_text("kept\n")
    before = tree_digest(tmp_path)
    out = tmp_path / out
    argv = ["--backbone", str(backbone), "--frame", str(FRAME), "--resolution", "32", "--out", str(out)]
    refused(capfd, show_attention.main, argv, "show_attention: error: " + says.format(out=out, tmp=tmp_path))
    assert tree_digest(tmp_path) == before and not (tmp_path / "new").exists()
    # before the work: checked ahead of the backbone, which here is not even a backbone
    argv[1] = str(tmp_path)
    refused(capfd, show_attention.main, argv, "show_attention: error: " + says.format(out=out, tmp=tmp_path))


def test_show_attention_never_writes_over_its_frame_or_a_foreign_file(capfd, backbone, tmp_path):
    """--out equal to --frame, or an existing file that is not an image, is refused before the work; an earlier
    sheet (an image) is replaced whole."""
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), cv2.imread(str(FRAME)))
    (tmp_path / "notes.png").write_text("not an image\n")
    before = tree_digest(tmp_path)
    base = ["--backbone", str(backbone), "--frame", str(frame), "--resolution", "32", "--out"]
    refused(capfd, show_attention.main, base + [str(frame)],
            f"show_attention: error: --out {frame} is the input --frame {frame}; refusing to write over an input")
    refused(capfd, show_attention.main, base + [str(tmp_path / "notes.png")],
            f"show_attention: error: --out {tmp_path / 'notes.png'} is not an image file; refusing to replace it")
    assert tree_digest(tmp_path) == before
    sheet = tmp_path / "sheet.jpg"
    sheet.write_bytes(FRAME.read_bytes())  # an earlier output: an image, replaced
    assert show_attention.main(base + [str(sheet)]) == 0
    assert cv2.imread(str(sheet)).shape == (64, 128, 3)  # input, mean and 6 heads: 2 rows of 4 tiles of 32
    assert sorted(os.listdir(tmp_path)) == ["frame.png", "notes.png", "sheet.jpg"]  # no temporary left


# ---- 3. a truncated frame is refused naming the file, without the codec's own line ----

@pytest.mark.parametrize("kind, why", [
    ("jpg", "truncated JPEG: no end-of-image marker (FF D9) after its image data"),
    ("png", "truncated PNG: no IEND chunk"),
], ids=["jpg", "png"])
def test_show_attention_refuses_a_truncated_frame(capfd, backbone, tmp_path, kind, why):
    source = FRAME if kind == "jpg" else tmp_path / "whole.png"
    if kind == "png":
        cv2.imwrite(str(source), cv2.imread(str(FRAME)))
    frame = _half(source, tmp_path / f"half.{kind}")
    before = tree_digest(tmp_path)
    refused(capfd, show_attention.main, ["--backbone", str(backbone), "--frame", str(frame), "--resolution", "32",
                                         "--out", str(tmp_path / "a.png")],
            f"show_attention: error: cannot read an image from {frame}: {why}")
    assert tree_digest(tmp_path) == before


def test_read_frame_keeps_whole_images_and_says_why_for_the_rest(tmp_path):
    assert frame_sources.read_frame(FRAME).shape == (480, 640, 3)
    padded = tmp_path / "padded.jpg"  # bytes after the end-of-image marker (some cameras append them) are fine
    padded.write_bytes(FRAME.read_bytes() + b"\x00" * 16 + b"trailer")
    assert (frame_sources.read_frame(padded) == frame_sources.read_frame(FRAME)).all()
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "text.jpg").write_text("not an image")
    for name, why in (("empty.jpg", "empty file"), ("text.jpg", "not an image OpenCV can decode"),
                      ("missing.jpg", "No such file or directory")):
        with pytest.raises(ValueError, match=f"^cannot read an image from {tmp_path / name}: {why}$"):
            frame_sources.read_frame(tmp_path / name)


@pytest.mark.parametrize("bad_at", [1, 2])  # mid-stream, and the folder's last frame
def test_a_truncated_frame_while_driving_stops_the_wheels(capfd, model_dir, tmp_path, bad_at):
    folder = tmp_path / "frames"
    folder.mkdir()
    names = ["000.jpg", "001.jpg", "002.jpg"]
    for i, name in enumerate(names):
        if i == bad_at:
            _half(FRAME, folder / name)
        else:
            (folder / name).write_bytes(FRAME.read_bytes())
    log = tmp_path / "commands.jsonl"
    before = tree_digest(folder)
    assert nav_run.main(["--run", str(model_dir), "--source", str(folder), "--rate", "50", "--commands",
                         str(log)]) == 0
    err = capfd.readouterr().err.splitlines()
    stop = f"nav.run: stop: bad frame: cannot read an image from {folder / names[bad_at]}: truncated JPEG: " \
           "no end-of-image marker (FF D9) after its image data"
    assert err.count(stop) == 1 and all(line.startswith("nav.run: ") for line in err), err
    assert "nav.run: fail-safe stops: {'bad frame': 1}" in err
    commands = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(commands) == len(names) + 1  # a command per frame (the bad one: a stop), then the last (0, 0)
    assert (commands[bad_at]["v"], commands[bad_at]["omega"]) == (0.0, 0.0)
    assert (commands[-1]["v"], commands[-1]["omega"]) == (0.0, 0.0)
    assert tree_digest(folder) == before


# ---- 4. float flags: finite and in range ----

NAV_RUN_FLAGS = [
    (["--rate", "inf"], "--rate must be a finite number > 0, got inf"),
    (["--rate", "nan"], "--rate must be a finite number > 0, got nan"),
    (["--rate", "-5"], "--rate must be a finite number > 0, got -5.0"),
    (["--reconnect-timeout", "inf"], "--reconnect-timeout must be a finite number > 0, got inf"),
    (["--reconnect-timeout", "nan"], "--reconnect-timeout must be a finite number > 0, got nan"),
    (["--reconnect-timeout", "-1"], "--reconnect-timeout must be a finite number > 0, got -1.0"),
    (["--command-timeout", "inf"], "--command-timeout must be a finite number > 0, got inf"),
    (["--command-timeout", "nan"], "--command-timeout must be a finite number > 0, got nan"),
    (["--command-timeout", "0"], "--command-timeout must be a finite number > 0, got 0.0"),
    (["--frames", "inf"], "argument --frames: invalid int value: 'inf'"),
    (["--rate", "fast"], "argument --rate: invalid float value: 'fast'"),
]


@pytest.mark.parametrize("flags, says", NAV_RUN_FLAGS, ids=[" ".join(f) for f, _ in NAV_RUN_FLAGS])
def test_nav_run_refuses_bad_float_flags_before_the_model_loads(capfd, tmp_path, flags, says):
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "000.png"), GOOD)
    before = tree_digest(tmp_path)
    # --run is an empty directory: a flag refused first is refused before any model is read
    refused(capfd, nav_run.main, ["--run", str(tmp_path), "--source", str(tmp_path / "frames"), *flags],
            f"nav.run: error: {says}")
    assert tree_digest(tmp_path) == before


def test_nav_run_refuses_a_non_finite_kinematics_flag(capfd, model_dir):
    refused(capfd, nav_run.main, ["--run", str(model_dir), "--source", "duckiebot:vitbot", "--trim", "nan"],
            "nav.run: error: kinematics trim must be a finite number, got nan")


EVALUATE_FLAGS = [
    (["--max-seconds", "inf"], "--max-seconds must be a finite number > 0, got inf"),
    (["--max-seconds", "nan"], "--max-seconds must be a finite number > 0, got nan"),
    (["--max-seconds", "0"], "--max-seconds must be a finite number > 0, got 0.0"),
    (["--baseline", "privileged", "--offset", "inf"], "--offset must be within +-0.2 m, got inf"),
    (["--baseline", "privileged", "--offset", "nan"], "--offset must be within +-0.2 m, got nan"),
    (["--offset", "inf"], "--offset is for --baseline privileged"),
]


@pytest.mark.parametrize("flags, says", EVALUATE_FLAGS, ids=[" ".join(f) for f, _ in EVALUATE_FLAGS])
def test_nav_evaluate_refuses_bad_float_flags(capfd, flags, says):
    who = [] if "--baseline" in flags else ["--baseline", "hsv"]
    refused(capfd, nav_evaluate.main, [*who, "--scene", "lane", "--laps", "1", *flags], f"evaluate: error: {says}")


BENCH_FLAGS = [
    (bench.main, "bench", ["--reps", "inf"], "argument --reps: invalid int value: 'inf'"),
    (bench.main, "bench", ["--depths", "nan"], "argument --depths: invalid int value: 'nan'"),
    (bench.main, "bench", ["--resolutions", "1e9"], "argument --resolutions: invalid int value: '1e9'"),
    (bench.main, "bench", ["--reps", "0"], "--reps must be >= 1, got 0"),
    (profile_step.main, "profile_step", ["--reps", "inf"], "argument --reps: invalid int value: 'inf'"),
    (profile_step.main, "profile_step", ["--rounds", "nan"], "argument --rounds: invalid int value: 'nan'"),
    (profile_step.main, "profile_step", ["--attention-chunk=-inf"],
     "argument --attention-chunk: invalid int value: '-inf'"),
    (profile_step.main, "profile_step", ["--attention-chunk", "0"], "--attention-chunk must be >= 1, got 0"),
]


@pytest.mark.parametrize("main, prog, flags, says", BENCH_FLAGS,
                         ids=[f"{p} {' '.join(f)}" for _, p, f, _ in BENCH_FLAGS])
def test_bench_clis_refuse_bad_numeric_flags_in_one_line(capfd, main, prog, flags, says):
    refused(capfd, main, flags, f"{prog}: error: {says}")


# ---- 2. a model whose orbax data is damaged: one line, also at interpreter exit ----

def _damaged(model_dir: Path, to: Path, how: str) -> Path:
    """A copy of the model with its largest orbax data file (a tensorstore OCDBT data file) damaged: bytes
    flipped or cut in half; or ("manifest") its OCDBT manifest overwritten; or ("metadata") orbax's
    _CHECKPOINT_METADATA made not JSON (orbax logged an absl ERROR dumping the file, then read the data)."""
    import shutil

    shutil.copytree(model_dir, to)
    if how == "metadata":
        (to / "params" / "_CHECKPOINT_METADATA").write_bytes(b"secret contents, not JSON \x00\x01")
        return to
    if how == "manifest":
        (to / "params" / "state" / "manifest.ocdbt").write_bytes(b"junk" * 10)
        return to
    data = max((p for p in (to / "params").rglob("*") if p.is_file() and p.parent.name == "d"),
               key=lambda p: p.stat().st_size)
    raw = bytearray(data.read_bytes())
    if how == "flipped":
        raw[:: max(1, len(raw) // 64)] = bytes(b ^ 0xFF for b in raw[:: max(1, len(raw) // 64)])
    else:
        raw = raw[: len(raw) // 2]
    data.write_bytes(bytes(raw))
    return to


CORRUPT = [
    ("nav.run", "flipped", lambda m, t: ["--source", str(t / "frames")], "nav.run: error: "),
    ("nav.run", "truncated", lambda m, t: ["--source", str(t / "frames")], "nav.run: error: "),
    ("nav.evaluate", "flipped", lambda m, t: ["--scene", "lane", "--laps", "1"], "evaluate: error: "),
    ("nav.evaluate", "manifest", lambda m, t: ["--scene", "lane", "--laps", "1"], "evaluate: error: "),
    ("nav.run", "metadata", lambda m, t: ["--source", str(t / "frames")], "nav.run: error: "),
    ("train.evaluate", "flipped", lambda m, t: ["--data", str(DATA), "--resolution", "32", "--json",
                                                str(t / "eval.json")], "evaluate: error: "),
]


@pytest.mark.parametrize("module, how, extra, prefix", CORRUPT, ids=[f"{m} {h}" for m, h, _, _ in CORRUPT])
def test_a_damaged_orbax_file_is_one_line_through_process_exit(model_dir, tmp_path, module, how, extra, prefix):
    model = _damaged(model_dir, tmp_path / "model", how)
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "000.png"), GOOD)
    before = tree_digest(tmp_path)
    proc = subprocess.run([sys.executable, "-m", module, "--run", str(model), *extra(model, tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith(f"{prefix}cannot read {model / 'params'}: "), proc.stderr
    assert "Traceback" not in proc.stderr and tree_digest(tmp_path) == before
    if how == "metadata":
        assert lines[0].endswith("_CHECKPOINT_METADATA is damaged (not a JSON object)"), lines


def _mp4(path: Path, frames: int = 20) -> bytes:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 48))
    for i in range(frames):
        writer.write(np.random.default_rng(i).integers(0, 256, (48, 64, 3), np.uint8))
    writer.release()
    return path.read_bytes()


@pytest.mark.parametrize("how", ["truncated", "damaged inside"])
def test_a_damaged_video_source_prints_nothing_of_ffmpeg(model_dir, tmp_path, how):
    """ffmpeg logs from C, some lines from its decoding threads after a read returned ("[mov,mp4,... @ 0x55..] moov
    atom not found", "[mpeg4 @ 0x..] header damaged"), naming no file. A video that does not open is one line
    naming it; one damaged inside plays, with nothing of ffmpeg's on stderr. In a process of its own: OpenCV
    reads ffmpeg's log level once per process."""
    data = bytearray(_mp4(tmp_path / "whole.mp4"))
    if how == "truncated":  # the index (moov atom) is written last: half a file does not open
        data = data[: len(data) // 2]
    else:
        for i in range(len(data) // 4, len(data) // 2, 7):
            data[i] ^= 0xFF
    video = tmp_path / "drive.mp4"
    video.write_bytes(bytes(data))
    before = tree_digest(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "nav.run", "--run", str(model_dir), "--source", str(video),
                           "--commands", str(tmp_path / "commands.jsonl")], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert " @ 0x" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    if how == "truncated":
        assert proc.returncode == 2 and proc.stderr.splitlines() == [
            f"nav.run: error: cannot open video source {str(video)!r}: not a video OpenCV can read (damaged, or a "
            "format it has no decoder for)"], proc.stderr
        assert tree_digest(tmp_path) == before
    else:
        assert proc.returncode == 0, proc.stderr
        assert any(line.startswith("nav.run: ended: end of input") for line in proc.stderr.splitlines()), proc.stderr


def test_the_orbax_leftover_filter_drops_tensorstore_task_reports_only():
    """A failed read's tasks that wrap a bare tensorstore future are reported with no orbax frame in sight (seen
    in 1 of ~4 runs of the "manifest" case above, before the refusal line); a task report of anyone else passes."""
    import logging

    from vitjax import store

    def report(error):
        text = "Task exception was never retrieved\nfuture: <Task finished coro=<_wrap_awaitable() done>>"
        return logging.LogRecord("asyncio", logging.ERROR, __file__, 1, text, None, (type(error), error, None))

    assert not store._not_an_orbax_task_report(report(ValueError('DATA_LOSS: Error opening "zarr3" driver: ...')))
    assert not store._not_an_orbax_task_report(report(ValueError("FAILED_PRECONDITION: Error reading shard entry")))
    assert store._not_an_orbax_task_report(report(ConnectionError("robot gone")))
    other = logging.LogRecord("asyncio", logging.ERROR, __file__, 1, "something else", None, None)
    assert store._not_an_orbax_task_report(other)
