"""train/dtype_compare.py end to end at 32x32 with one block: the float32 and bf16 runs, one JSON; refusals."""

import contextlib
import io
import json

import numpy as np
import pytest

from train import dtype_compare, run
from train.datasets import synthetic_voc
from cli import run_record

TINY = ["--blocks", "1", "--resolution", "32", "--epochs-head", "1", "--epochs-finetune", "1", "--epoch-size", "4",
        "--batch-size", "2", "--workers", "1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return synthetic_voc.write(tmp_path_factory.mktemp("voc") / "voc", size=32,
                               counts=(("train", 4), ("val", 2), ("test", 2)))


@pytest.fixture(scope="module")
def compared(data, tmp_path_factory):
    base = tmp_path_factory.mktemp("compare")
    argv = ["--data", str(data), "--runs", str(base / "runs"), "--json", str(base / "c.json"), *TINY]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert dtype_compare.main(argv) == 0
    return base, argv, printed.getvalue()


def _records(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_json_holds_both_runs_curves_and_ratios(compared):
    base, argv, out = compared
    rec = json.loads((base / "c.json").read_text())
    assert rec["command"] == "python -m train.dtype_compare " + " ".join(argv)
    for key in run_record.RECORD_KEYS:
        assert key in rec
    for dtype in ("float32", "bfloat16"):
        entry, records = rec[dtype], _records(base / "runs" / dtype)
        assert [(c["phase"], c["epoch"]) for c in entry["curve"]] == [("head", 1), ("finetune", 1)]
        assert [c["train_loss"] for c in entry["curve"]] == [r["train_loss"] for r in records]
        test = json.loads((base / "runs" / dtype / "test_metrics.json").read_text())
        assert entry["test"]["miou"] == test["miou"] and entry["test"]["epoch"] == test["epoch"]
    cfgs = {d: json.loads((base / "runs" / d / "config.json").read_text()) for d in ("float32", "bfloat16")}
    assert "compute_dtype" not in cfgs["float32"] and cfgs["bfloat16"]["compute_dtype"] == "bfloat16"
    same = lambda cfg: {k: v for k, v in cfg.items() if k not in ("compute_dtype", "out", "model")}  # noqa: E731
    assert same(cfgs["bfloat16"]) == same(cfgs["float32"]) and len(same(cfgs["float32"])) > 10
    f32, bf16 = rec["float32"], rec["bfloat16"]
    ratio = rec["bf16_over_f32"]
    assert ratio["finetune_step_time"] == pytest.approx(bf16["training"]["finetune_step_s"]
                                                        / f32["training"]["finetune_step_s"])
    assert ratio["test_miou"] == pytest.approx(bf16["test"]["miou"] - f32["test"]["miou"])
    # the same start, order and data: bf16 rounding moves the losses a little, not a lot
    a, b = (np.array([c["train_loss"] for c in r["curve"]]) for r in (f32, bf16))
    assert not np.array_equal(a, b) and np.allclose(a, b, rtol=0.05)
    assert "float32" in out and "bfloat16" in out and "wrote" in out


def test_the_float32_run_is_a_plain_train_run(compared, data, tmp_path):
    base, _, _ = compared
    argv = ["--data", str(data), "--preset", "cpu", "--init", "random", *TINY, "--out", str(tmp_path / "plain")]
    with contextlib.redirect_stdout(io.StringIO()):
        assert run.main(argv) == 0
    assert ([r["train_loss"] for r in _records(tmp_path / "plain")]
            == [r["train_loss"] for r in _records(base / "runs" / "float32")])


def test_existing_runs_and_foreign_json_are_refused(compared, data, tmp_path, capsys):
    base, argv, _ = compared
    assert dtype_compare.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "runs/float32 already exists; choose another --runs" in err and len(err.splitlines()) == 1
    foreign = tmp_path / "notes.json"
    foreign.write_text('{"mine": 1}')
    argv = ["--data", str(data), "--runs", str(tmp_path / "r"), "--json", str(foreign), *TINY]
    assert dtype_compare.main(argv) == 2
    assert "is not a result written by python -m train.dtype_compare" in capsys.readouterr().err
    assert foreign.read_text() == '{"mine": 1}' and not (tmp_path / "r").exists()
