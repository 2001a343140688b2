"""The train.pretrain CLI on the bundled frames: outputs, the backbone in train.run --init, the .pth export read
back by convert.dino_to_flax, kill-and-resume equal to uninterrupted, and refused inputs."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from train.pretrain import cli as pretrain
from train.pretrain import multicrop
from train.pretrain import config as pretrain_config
from train.datasets import synthetic_voc
from vitjax import dino_model, vit

ROOT = Path(__file__).resolve().parents[1]
FRAMES = ROOT / "data" / "duckietown_sim" / "train" / "JPEGImages"
# 1 block at 32 px global / 16 px local crops, a small head: 2 steps of 4 images per epoch, 2 epochs
TINY = ["--init", "random", "--preset", "cpu", "--blocks", "1", "--global-size", "32", "--local-size", "16",
        "--local-crops-number", "2", "--batch-size", "4", "--epochs", "2", "--epoch-size", "8", "--out-dim", "128",
        "--head-hidden", "64", "--bottleneck", "32", "--workers", "2"]


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    """`python -m MODULE ARGS` sharing XLA's persistent cache (later processes skip compiling the same step)."""
    cache = os.environ["JAX_COMPILATION_CACHE_DIR"]  # the suite's one cache (tests/conftest.py)
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=cache,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")

    def call(module, *args):
        return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=600)

    return call


@pytest.fixture(scope="module")
def uninterrupted(cli, tmp_path_factory):
    out = tmp_path_factory.mktemp("pre") / "full"
    proc = cli("train.pretrain", "--frames", FRAMES, "--out", out, *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_pretrain_writes_every_output(uninterrupted):
    out, proc = uninterrupted
    for name in ("config.json", "metrics.jsonl", "curves.json", "curves.png", "backbone/meta.json", "dino/dino.json",
                 "checkpoint.pth"):
        assert (out / name).is_file(), name
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [1, 2] and all(np.isfinite(r["loss"]) for r in records)
    assert records[0]["momentum"] < records[1]["momentum"] < 1  # cosine towards 1
    curves = json.loads((out / "curves.json").read_text())
    assert curves["loss"] == [r["loss"] for r in records] and curves["teacher_temp"] == [0.04, 0.04]
    assert "dino 2/2: loss" in proc.stderr and "pretrained 2 epochs (4 steps on 70 frames)" in proc.stdout
    backbone, config = vit.load(out / "backbone")
    record, state = dino_model.load(out / "dino")
    assert config.depth == 1 and record["epoch"] == 2 and state["center"].shape == (1, 128)
    for a, b in zip(_leaves(backbone), _leaves(state["teacher"]["backbone"]), strict=True):
        np.testing.assert_array_equal(a, b)  # backbone/ is the teacher's
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(state["teacher"]), _leaves(state["student"])))


def test_backbone_trains_in_train_run(uninterrupted, cli, tmp_path):
    out, _ = uninterrupted
    data = synthetic_voc.write(tmp_path / "voc", size=32, counts=(("train", 4), ("val", 2), ("test", 2)))
    proc = cli("train.run", "--data", data, "--init", out / "backbone", "--resolution", "32", "--epochs-head", "1",
               "--epochs-finetune", "1", "--epoch-size", "2", "--batch-size", "2", "--workers", "1",
               "--out", tmp_path / "seg")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "mIoU" in proc.stdout
    assert json.loads((tmp_path / "seg" / "config.json").read_text())["model"]["init"] == f"backbone {out / 'backbone'}"


def test_pth_export_reads_back_through_dino_to_flax(uninterrupted, tmp_path):
    torch = pytest.importorskip("torch")
    from convert import dino_to_flax

    out, _ = uninterrupted
    ckpt = torch.load(out / "checkpoint.pth", map_location="cpu", weights_only=True)
    assert set(ckpt) >= {"student", "teacher", "epoch", "dino_loss"} and ckpt["epoch"] == 2
    assert "module.backbone.blocks.0.attn.qkv.weight" in ckpt["student"]
    assert ckpt["teacher"]["head.last_layer.weight_v"].shape == (128, 32)
    assert tuple(ckpt["dino_loss"]["center"].shape) == (1, 128)
    assert dino_to_flax.main(["--checkpoint", str(out / "checkpoint.pth"), "--out", str(tmp_path / "back")]) == 0
    for a, b in zip(_leaves(vit.load(tmp_path / "back")[0]), _leaves(vit.load(out / "backbone")[0]), strict=True):
        np.testing.assert_array_equal(a, b)


def test_kill_and_resume_equals_uninterrupted(uninterrupted, cli, tmp_path):
    full, _ = uninterrupted
    out = tmp_path / "killed"
    proc = cli("train.pretrain", "--frames", FRAMES, "--out", out, *TINY, "--kill-at-step", "3")  # epoch 2, step 2
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert [json.loads(x)["epoch"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1]
    proc = cli("train.pretrain", "--out", out, "--resume", "--workers", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    losses = lambda d: [json.loads(x)["loss"] for x in (d / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    assert losses(out) == losses(full)
    _, resumed = dino_model.load(out / "dino")
    _, straight = dino_model.load(full / "dino")
    for a, b in zip(_leaves(resumed), _leaves(straight), strict=True):
        np.testing.assert_array_equal(a, b)


def _refused(capsys, argv):
    assert pretrain.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("train.pretrain: error: "), err
    return err


def test_hostile_inputs_are_refused(tmp_path, capsys):
    base = ["--init", "random", "--preset", "cpu"]
    assert "no such file or directory" in _refused(capsys, ["--frames", str(tmp_path / "nope"), "--out",
                                                            str(tmp_path / "a"), *base])
    assert not (tmp_path / "a").exists()  # a refused run leaves nothing behind
    (tmp_path / "empty").mkdir()
    assert "no images" in _refused(capsys, ["--frames", str(tmp_path / "empty"), "--out", str(tmp_path / "b"), *base])
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert "not a train.pretrain run" in _refused(capsys, ["--frames", str(FRAMES), "--out", str(foreign), *base])
    assert (foreign / "notes.txt").read_text() == "mine" and sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    assert "nothing to resume" in _refused(capsys, ["--out", str(tmp_path / "c"), "--resume"])
    assert "inside the input --frames" in _refused(capsys, ["--frames", str(tmp_path), "--out",
                                                            str(tmp_path / "inside"), *base])
    assert "--init" in _refused(capsys, ["--frames", str(FRAMES), "--out", str(tmp_path / "d"), "--init",
                                         str(tmp_path / "nobackbone")])
    assert "multiple of 8" in _refused(capsys, ["--frames", str(FRAMES), "--out", str(tmp_path / "e"), *base,
                                                "--local-size", "30"])
    assert "--epoch-size 500" in _refused(capsys, ["--frames", str(FRAMES), "--out", str(tmp_path / "f"), *base,
                                                   "--epoch-size", "500"])


def test_an_existing_run_needs_resume(uninterrupted, capsys):
    out, _ = uninterrupted
    assert "already holds a run" in _refused(capsys, ["--frames", str(FRAMES), "--out", str(out), *TINY])
    assert "do not pass --epochs" in _refused(capsys, ["--out", str(out), "--resume", "--epochs", "3"])
    assert "has only 1 blocks" in _refused(capsys, ["--frames", str(FRAMES), "--out", str(out.parent / "deeper"),
                                                    "--init", str(out / "backbone"), "--blocks", "2"])


def test_colour_and_blur_flags_reach_the_crops_and_are_checked(capsys, tmp_path):
    args = pretrain_config.parser(pretrain.__doc__).parse_args(
        ["--frames", str(FRAMES), "--init", "random", "--preset", "cpu", "--out", str(tmp_path / "r"), "--hue", "0",
         "--p-grayscale", "0", "--p-solarize", "0.5", "--saturation", "0.3", "--p-jitter", "0.7",
         "--p-blur-first", "0.25", "--p-blur-second", "0", "--p-blur-local", "0.75"])
    crops = pretrain.multicrop_config(pretrain_config.resolve(args))
    assert (crops.jitter, crops.p_grayscale, crops.p_solarize, crops.p_jitter) == ((0.4, 0.4, 0.3, 0.0), 0.0, 0.5, 0.7)
    assert crops.blur == (0.25, 0.0, 0.75)
    default = pretrain.multicrop_config(pretrain_config.PretrainConfig(frames="x", init="random"))
    assert default == multicrop.MultiCropConfig()  # DINO's own augmentation unless told otherwise
    base = ["--frames", str(FRAMES), "--init", "random", "--preset", "cpu"]
    assert "--hue must be in [0, 0.5], got 0.7" in _refused(capsys, [*base, "--out", str(tmp_path / "h"), "--hue", "0.7"])
    assert "--p-blur-local must be in [0, 1], got 1.5" in _refused(capsys, [*base, "--out", str(tmp_path / "b"),
                                                                             "--p-blur-local", "1.5"])
    assert "--p-grayscale must be in [0, 1], got 1.5" in _refused(capsys, [*base, "--out", str(tmp_path / "g"),
                                                                         "--p-grayscale", "1.5"])
    assert "--brightness must be >= 0, got -0.1" in _refused(capsys, [*base, "--out", str(tmp_path / "b"),
                                                                      "--brightness", "-0.1"])


def test_simulator_frames_on_the_fly_are_rendered_once(cli, tmp_path):
    out = tmp_path / "sim"
    tiny = [a if a != "8" else "4" for a in TINY]  # --epoch-size 4: the 4 rendered frames
    proc = cli("train.pretrain", "--frames", "sim:4", "--out", out, *tiny)
    assert proc.returncode == 0, proc.stderr[-3000:]
    frames = sorted(p.name for p in (out / "sim_frames").iterdir())
    assert frames == ["vitjax_loop_0000.jpg", "vitjax_loop_0002.jpg", "vitjax_obstacles_0001.jpg",
                      "vitjax_obstacles_0003.jpg"]
    image = cv2.imread(str(out / "sim_frames" / frames[0]))
    assert image.shape == (480, 640, 3) and image.std() > 10  # a rendered camera frame, not a blank
    assert json.loads((out / "config.json").read_text())["frames"] == "sim:4"
    assert vit.load(out / "backbone")[1].depth == 1
    stamp = (out / "sim_frames" / frames[0]).stat().st_mtime_ns
    proc = cli("train.pretrain", "--out", out, "--resume")  # finished: reuses the frames, renders nothing
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "sim_frames" / frames[0]).stat().st_mtime_ns == stamp
    (out / "sim_frames" / frames[0]).unlink()
    proc = cli("train.pretrain", "--out", out, "--resume")
    assert proc.returncode == 2 and "holds 3 frames, not the 4 of --frames sim:4" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("spec", ["sim:0", "sim:x", "sim:"])
def test_a_bad_simulator_source_is_refused(spec, capsys, tmp_path):
    out = tmp_path / "r"
    assert "the simulator source is sim or sim:N" in _refused(capsys, ["--frames", spec, "--out", str(out),
                                                                       "--init", "random", "--preset", "cpu"])
    assert not (out / "sim_frames").exists()


def test_ibot_run_resumes_exactly_and_exports_dino_layout(cli, tmp_path):
    """--patch-loss-weight: both terms logged, kill-and-resume equal to uninterrupted (the masks are a function of
    (seed, epoch, index) too, the masked_embed is in the checkpoint), dino/ and backbone/ in DINO's layout."""
    ibot = [*TINY, "--patch-loss-weight", "0.5", "--mask-prob", "1"]
    full = tmp_path / "full"
    proc = cli("train.pretrain", "--frames", FRAMES, "--out", full, *ibot)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "patch " in proc.stderr
    records = [json.loads(x) for x in (full / "metrics.jsonl").read_text().splitlines()]
    for r in records:
        assert r["patch_loss"] > 0 and r["loss"] == pytest.approx(r["cls_loss"] + 0.5 * r["patch_loss"], rel=1e-5)
    curves = json.loads((full / "curves.json").read_text())
    assert curves["patch_loss"] == [r["patch_loss"] for r in records]
    out = tmp_path / "killed"
    proc = cli("train.pretrain", "--frames", FRAMES, "--out", out, *ibot, "--kill-at-step", "3")
    assert proc.returncode == -9, proc.stderr[-2000:]
    proc = cli("train.pretrain", "--out", out, "--resume", "--workers", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    untimed = lambda r: {k: v for k, v in r.items() if k not in ("step_s", "images_per_s")}  # noqa: E731
    assert [untimed(json.loads(x)) for x in (out / "metrics.jsonl").read_text().splitlines()] == [
        untimed(r) for r in records]
    _, resumed = dino_model.load(out / "dino")
    record, straight = dino_model.load(full / "dino")
    assert set(straight["student"]) == {"backbone", "head"}  # the masked_embed stays out of DINO's layout
    for a, b in zip(_leaves(resumed), _leaves(straight), strict=True):
        np.testing.assert_array_equal(a, b)
    params, config = vit.load(full / "backbone")
    assert config.depth == 1


def test_runs_from_before_the_patch_loss_resume_as_dino(tmp_path, capsys):
    cfg = pretrain_config.resolve(pretrain_config.parser("x").parse_args(
        ["--frames", str(FRAMES), "--init", "random", "--preset", "cpu", "--out", str(tmp_path)]))
    pretrain_config.write(cfg, tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    for name in pretrain_config.ADDED_FIELDS:
        del saved[name]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    old = pretrain_config.read(tmp_path / "config.json")
    assert old == cfg and old.patch_loss_weight == 0 and pretrain.multicrop_config(old).blur == (1.0, 0.1, 0.5)
    base = ["--frames", str(FRAMES), "--init", "random", "--preset", "cpu"]
    assert "--mask-ratio must satisfy 0 < MIN <= MAX < 1, got 0.6 0.2" in _refused(
        capsys, [*base, "--out", str(tmp_path / "m"), "--mask-ratio", "0.6", "0.2"])
    assert "--patch-loss-weight must be >= 0, got -1.0" in _refused(
        capsys, [*base, "--out", str(tmp_path / "w"), "--patch-loss-weight", "-1"])
    assert "--mask-prob must be in [0, 1], got 2.0" in _refused(capsys, [*base, "--out", str(tmp_path / "p"),
                                                                         "--mask-prob", "2"])
