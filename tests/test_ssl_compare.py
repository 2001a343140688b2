"""train/pretrain/ssl_compare.py end to end at 32x32 with one block: both head runs, both k-NN probes, one JSON; refusals."""

import contextlib
import io
import json

import jax
import numpy as np
import pytest

from train.pretrain import knn, knn_probe
from train.pretrain import ssl_compare
from train.datasets import synthetic_voc
from vitjax import segmenter, vit
from cli import run_record

TINY = ["--resolution", "32", "--epochs-head", "1", "--epoch-size", "4", "--batch-size", "2", "--workers", "1",
        "--k", "5"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return synthetic_voc.write(tmp_path_factory.mktemp("voc") / "voc", size=32,
                               counts=(("train", 4), ("val", 2), ("test", 2)))


@pytest.fixture(scope="module")
def ssl(tmp_path_factory):
    """A 1-block stand-in for train.pretrain's RUN/backbone: another random draw than the seed-0 one."""
    params = vit.init(jax.random.key(7), vit.ViTConfig(depth=1))
    return vit.save(tmp_path_factory.mktemp("pretrain") / "backbone", params, vit.ViTConfig(depth=1),
                    {"test": "stand-in"}), params


@pytest.fixture(scope="module")
def compared(data, ssl, tmp_path_factory):
    base = tmp_path_factory.mktemp("compare")
    argv = ["--ssl", str(ssl[0]), "--data", str(data), "--runs", str(base / "runs"), "--json", str(base / "c.json"),
            *TINY]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert ssl_compare.main(argv) == 0
    return base, argv, printed.getvalue()


def test_json_holds_both_backbones_head_and_knn(compared):
    base, argv, out = compared
    rec = json.loads((base / "c.json").read_text())
    assert list(rec)[:5] == list(run_record.RECORD_KEYS)
    assert rec["command"] == "python -m train.pretrain.ssl_compare " + " ".join(argv)
    s = rec["settings"]
    assert (s["phase"], s["blocks"], s["resolution"], s["epochs_head"], s["epoch_size"], s["seed"], s["k"]) == \
        ("head", 1, 32, 1, 4, 0, 5)
    for name in ("random", "ssl"):
        run = base / "runs" / name
        config = json.loads((run / "config.json").read_text())
        assert (config["phase"], config["blocks"], config["epochs_head"], config["preset"]) == ("head", 1, 1, "cpu")
        test = json.loads((run / "test_metrics.json").read_text())
        head = rec[name]["head"]
        assert {k: head[k] for k in ("miou", "macc", "f1", "patches")} == \
            {k: test[k] for k in ("miou", "macc", "f1", "patches")}
        assert head["patches"] == rec[name]["knn"]["patches"] == 2 * 9  # the test split's labelled patches
        assert rec[name]["knn"]["train_patches"] == 4 * 9 and 0 < rec[name]["knn"]["miou"] <= 1
        assert head["training"]["epochs"] == 1
    assert rec["random"]["init"] == "random" and rec["ssl"]["init"] == rec["ssl_backbone"]
    for part in ("head", "knn"):
        for k in ("miou", "macc"):
            assert rec["delta"][part][k] == rec["ssl"][part][k] - rec["random"][part][k]
    assert "head mIoU" in out and "\nrandom " in out and "\nssl " in out and "\ndelta " in out


def test_the_probes_see_the_backbones_the_head_runs_trained_on(compared, ssl):
    """The head phase freezes the backbone: each run's exported backbone is the one its k-NN probe used."""
    base, _, _ = compared
    random_params, _ = knn.random_backbone(0, 1)
    for name, want in (("random", random_params), ("ssl", ssl[1])):
        got = segmenter.load(base / "runs" / name).params["backbone"]
        jax.tree.map(np.testing.assert_array_equal, got, want)


def test_knn_entry_equals_the_knn_probe_cli(compared, data, ssl, tmp_path):
    base, _, _ = compared
    out = tmp_path / "knn.json"
    assert knn_probe.main(["--backbone", str(ssl[0]), "--data", str(data), "--resolution", "32", "--k", "5",
                           "--json", str(out)]) == 0
    want = json.loads(out.read_text())["results"]
    got = json.loads((base / "c.json").read_text())["ssl"]["knn"]
    keys = ("miou", "macc", "f1", "patches")
    assert {k: got[k] for k in keys} == {k: want[k] for k in keys}


def _refused(capsys, argv, message):
    assert ssl_compare.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ssl_compare: error: ") and message in err, err


def test_ssl_that_is_not_a_backbone_is_refused_before_any_run(data, tmp_path, capsys):
    runs = tmp_path / "runs"
    argv = ["--data", str(data), "--runs", str(runs), "--json", str(tmp_path / "c.json"), *TINY]
    _refused(capsys, ["--ssl", str(data), *argv], "is not a vitjax backbone directory: meta.json is missing")
    _refused(capsys, ["--ssl", str(tmp_path / "nope"), *argv], "no such directory")
    assert not runs.exists() and not (tmp_path / "c.json").exists()


def test_existing_runs_are_not_reused(compared, data, ssl, capsys):
    base, argv, _ = compared
    before = (base / "c.json").read_text()
    _refused(capsys, argv, "runs/random already exists; choose another --runs")
    assert (base / "c.json").read_text() == before


def test_eval_data_scores_both_probes_on_every_split_pooled(data, ssl, tmp_path, capsys):
    """--eval-data: the k-NN on the pooled splits equals knn_probe on them; the heads are each run's model/ scored
    by train.evaluate on the same images; a dataset of other classes is refused before any run."""
    extra = synthetic_voc.write(tmp_path / "extra", size=32, counts=(("train", 2), ("val", 1), ("test", 1)), seed=5)
    argv = ["--ssl", str(ssl[0]), "--data", str(data), "--eval-data", str(extra), "--runs", str(tmp_path / "runs"),
            "--json", str(tmp_path / "c.json"), *TINY]
    assert ssl_compare.main(argv) == 0
    assert "--eval-data" in capsys.readouterr().out
    rec = json.loads((tmp_path / "c.json").read_text())
    assert rec["eval_data"] == {"data": str(extra), "splits": "train+val+test", "images": 4}
    from train import scoring, steps
    from train.datasets import voc as voc_dataset
    from train.datasets import loader as loader_lib

    names = voc_dataset.read_class_names(data)
    pooled = ssl_compare.pooled_splits(extra, names)
    loader = loader_lib.Loader(1)
    try:
        want = knn.probe(ssl[1], vit.ViTConfig(depth=1), voc_dataset.load_split(data, "train"), pooled, 32,
                         len(names), loader, k=5)
        model = segmenter.load(tmp_path / "runs" / "random")
        head = scoring.evaluate(model.params, model.config, pooled, 32, loader, steps.Placement.create(1))
    finally:
        loader.close()
    got = rec["ssl"]["eval_data"]
    assert {k: got["knn"][k] for k in ("miou", "macc", "patches")} == {k: want[k] for k in ("miou", "macc", "patches")}
    assert got["knn"]["patches"] == 4 * 9
    assert {k: rec["random"]["eval_data"]["head"][k] for k in ("miou", "macc", "patches")} == \
        {k: head[k] for k in ("miou", "macc", "patches")}
    for part in ("head", "knn"):
        assert rec["delta"]["eval_data"][part]["miou"] == got[part]["miou"] - rec["random"]["eval_data"][part]["miou"]
    (extra / "class_names.txt").write_text("_background_\nroad\n")
    argv[argv.index(str(tmp_path / "runs"))] = str(tmp_path / "runs2")
    _refused(capsys, argv, f"--eval-data {extra}: its classes ['_background_', 'road'] differ from --data's")
    assert not (tmp_path / "runs2").exists()
