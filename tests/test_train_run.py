"""The train.run CLI end to end at 32x32 with one block: outputs, kill-and-resume exactness, refusals, evaluate."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from train import checkpoints, run
from train.datasets import synthetic_voc
from train import evaluate as evaluate_cli

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--init", "random", "--blocks", "1", "--resolution", "32", "--epochs-head", "2", "--epochs-finetune", "2",
        "--epoch-size", "8", "--batch-size", "2", "--workers", "2"]  # 4 steps per epoch, 16 in all
QUALITY = ("train_loss", "val_loss", "val_macc", "val_miou", "val_f1", "val_acc")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return synthetic_voc.write(tmp_path_factory.mktemp("voc") / "voc", size=48,
                               counts=(("train", 6), ("val", 3), ("test", 3)))


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    """Runs `python -m train.run ARGS`; the processes share XLA's persistent cache (later ones skip compiling)."""
    cache = os.environ["JAX_COMPILATION_CACHE_DIR"]  # the suite's one cache (tests/conftest.py)
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=cache,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return lambda *args: _cli(env, *args)


def _cli(env, *args):
    return subprocess.run([sys.executable, "-m", "train.run", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


def _quality(run_dir):
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [(r["phase"], r["epoch"]) + tuple(r[k] for k in QUALITY) for r in records]


@pytest.fixture(scope="module")
def uninterrupted(data, tmp_path_factory, cli):
    out = tmp_path_factory.mktemp("runs") / "full"
    proc = cli("--data", data, "--out", out, *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_run_writes_every_output(uninterrupted):
    out, proc = uninterrupted
    for name in ("config.json", "metrics.jsonl", "curves.png", "predictions.png", "test_metrics.json",
                 "model/model.json"):
        assert (out / name).is_file(), name
    assert "warning: --init random" in proc.stderr
    assert "test (" in proc.stdout and "mIoU" in proc.stdout
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [(r["phase"], r["epoch"]) for r in records] == [("head", 1), ("head", 2), ("finetune", 1), ("finetune", 2)]
    assert all(r["patches_per_s"] > 0 for r in records)
    test = json.loads((out / "test_metrics.json").read_text())
    assert test["patches"] == 3 * 16  # 3 test images of 4x4 patches, none on the ignored border
    assert 0 <= test["miou"] <= 1 and 0 <= test["macc"] <= 1
    # orbax kept exactly the latest and the best epoch of each phase
    for phase in ("head", "finetune"):
        kept = sorted(int(p.name) for p in (out / "checkpoints" / phase).iterdir() if p.name.isdigit())
        best = max((r for r in records if r["phase"] == phase), key=lambda r: (r["val_macc"], -r["epoch"]))["epoch"]
        assert kept == sorted({2, best})


def test_kill_and_resume_ends_like_an_uninterrupted_run(data, uninterrupted, tmp_path, cli):
    full, _ = uninterrupted
    out = tmp_path / "killed"
    proc = cli("--data", data, "--out", out, *TINY, "--kill-at-step", 6)  # head epoch 2, third step
    assert proc.returncode == -9, proc.stderr[-3000:]
    ck = checkpoints.PhaseCheckpoints(out / "checkpoints" / "head")
    assert ck.latest_epoch == 1  # the epoch in progress was lost, the finished one is intact
    ck.close()
    proc = cli("--out", out, "--resume", "--kill-at-step", 9)  # finetune epoch 1, second step
    assert proc.returncode == -9, proc.stderr[-3000:]
    proc = cli("--out", out, "--resume")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _quality(out) == _quality(full)
    assert json.loads((out / "test_metrics.json").read_text()) == json.loads((full / "test_metrics.json").read_text())


def test_vitjax_load_returns_the_trained_model(uninterrupted, data):
    import vitjax
    from train.datasets import voc as voc_dataset
    from train.datasets.augment import resize

    out, _ = uninterrupted
    model = vitjax.load(out)
    assert model.config.backbone.depth == 1 and model.config.head.kind == "mlp" and model.resolution == 32
    assert model.class_names == synthetic_voc.CLASS_NAMES
    split = voc_dataset.load_split(data, "test")
    image, _ = resize(split.images[0], split.labels[0], 32)
    labels = np.asarray(model.predict(image[None]))
    assert labels.shape == (1, 4, 4) and labels.dtype == np.int32 and labels.max() < 7
    lp = np.asarray(model.log_probs(image[None]))
    np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0, atol=1e-5)


def test_evaluate_cli_at_several_resolutions(uninterrupted, data, capsys):
    out, _ = uninterrupted
    assert evaluate_cli.main(["--run", str(out), "--data", str(data), "--resolution", "32", "48",
                              "--workers", "1"]) == 0
    table = capsys.readouterr().out
    assert "mIoU" in table and "\n        32 " in table and "\n        48 " in table
    report = json.loads((out / "evaluate_test.json").read_text())
    assert report["results"]["32"]["patches"] < report["results"]["48"]["patches"]
    test = json.loads((out / "test_metrics.json").read_text())
    assert report["results"]["32"]["miou"] == pytest.approx(test["miou"], abs=1e-9)
    # per-class IoU: its mean over the classes present is the mIoU; the run's training time from metrics.jsonl
    ious = report["results"]["32"]["iou_per_class"]
    assert len(ious) == len(report["class_names"]) and "IoU _background_" in table
    assert np.mean([v for v in ious if v is not None]) == pytest.approx(test["miou"], abs=1e-9)
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert report["training"]["epochs"] == len(records)
    assert report["training"]["seconds"] == pytest.approx(sum(r["epoch_s"] for r in records), abs=0.1)


def test_evaluate_bf16_agreement(uninterrupted, data, tmp_path):
    out, _ = uninterrupted
    report_path = tmp_path / "bf16.json"
    assert evaluate_cli.main(["--run", str(out), "--data", str(data), "--resolution", "32", "--workers", "1",
                              "--compute-dtype", "bfloat16", "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["command"].startswith("python -m train.evaluate --run ") and "machine" in report
    row = report["results"]["32"]
    bf16 = row["bfloat16"]
    assert bf16["patches"] == row["patches"] and 0.9 <= bf16["agreement_with_float32"] <= 1.0


def _refused(capsys, argv, message):
    assert run.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("train.run: error: ") and message in err[0], err


def test_bad_data_is_refused_before_training(data, tmp_path, capsys):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(data, bad)
    base = ["--data", str(bad), "--init", "random", "--blocks", "1", "--resolution", "32"]
    _refused(capsys, base[:-1] + ["36", "--out", str(tmp_path / "a")], "resolution must be a positive multiple of 8")
    (bad / "val" / "SegmentationClass" / "0001.npy").unlink()
    _refused(capsys, base + ["--out", str(tmp_path / "b")], "missing label file")
    np.save(bad / "val" / "SegmentationClass" / "0001.npy", np.zeros((10, 10), np.int32))
    _refused(capsys, base + ["--out", str(tmp_path / "c")], "size mismatch")
    np.save(bad / "val" / "SegmentationClass" / "0001.npy", np.full((48, 48), 9, np.int32))
    _refused(capsys, base + ["--out", str(tmp_path / "d")], "label ids [9] are outside class_names.txt")
    np.save(bad / "val" / "SegmentationClass" / "0001.npy", np.zeros((48, 48), np.int32))
    shutil.rmtree(bad / "test" / "JPEGImages")
    (bad / "test" / "JPEGImages").mkdir()
    _refused(capsys, base + ["--out", str(tmp_path / "e")], "split 'test' is empty")
    assert not any((tmp_path / x).exists() for x in "abcde")  # nothing was written


def test_flag_refusals(data, tmp_path, capsys, uninterrupted):
    full, _ = uninterrupted
    _refused(capsys, ["--out", str(tmp_path / "none"), "--resume"], "nothing to resume")
    _refused(capsys, ["--out", str(full), "--resume", "--epochs-head", "5"], "do not pass --epochs-head")
    _refused(capsys, ["--data", str(data), "--out", str(full), "--init", "random"], "already holds a run")
    _refused(capsys, ["--data", str(data), "--out", str(tmp_path / "x"), "--init", str(tmp_path / "nope")],
             "no such directory")


def test_finetune_phase_alone_from_a_trained_run(data, uninterrupted, tmp_path, cli):
    full, _ = uninterrupted
    out = tmp_path / "ft"
    proc = cli("--data", data, "--out", out, "--phase", "finetune", *TINY[2:], "--init", full)
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [(r["phase"], r["epoch"]) for r in records] == [("finetune", 1), ("finetune", 2)]
    assert json.loads((out / "config.json").read_text())["model"]["init"] == f"run {full}"
    assert not (out / "checkpoints" / "head").exists()
