"""train/pretrain/knn.py and knn_probe.py: DINO's weighted k-NN vote (by hand and against a brute-force reference),
the frozen patch features, the random backbone train.run starts from, and the CLI (JSON with its run record,
refusals)."""

import json
import math

import jax
import numpy as np
import pytest

from train.datasets import augment
from train.pretrain import knn, knn_probe
from train.datasets import synthetic_voc
from train.datasets import loader as loader_lib
from train.datasets.voc import Split
from vitjax import heads, preprocess, segmenter, vit
from cli import run_record

S = 1 / math.sqrt(2)
# Four unit train features in 2-D and their classes; the query [1, 0] has cosine 1, 0, 0.7071, -1 with them.
TRAIN = np.array([[1, 0], [0, 1], [S, S], [-1, 0]], np.float32)
LABELS = np.array([0, 1, 1, 2], np.int32)
QUERY = np.array([[1, 0]], np.float32)


@pytest.mark.parametrize("k, temperature, votes, winner", [
    (2, 1.0, [math.e, math.exp(S), 0], 0),  # neighbours 0 (sim 1) and 2 (sim 0.71)
    (3, 1.0, [math.e, math.exp(S) + 1, 0], 1),  # + neighbour 1 (sim 0): class 1's two votes outweigh class 0's one
    (3, 0.1, [math.exp(10), math.exp(S / 0.1) + 1, 0], 0),  # same neighbours, sharper weights: the closest wins
    (4, 1.0, [math.e, math.exp(S) + 1, math.exp(-1)], 1),  # every train row votes, the farthest too
])
def test_vote_by_hand(k, temperature, votes, winner):
    got = knn.knn_votes(TRAIN, LABELS, QUERY, 3, k=k, temperature=temperature)
    np.testing.assert_allclose(got, [votes], rtol=1e-6)
    assert knn.knn_predict(TRAIN, LABELS, QUERY, 3, k=k, temperature=temperature).tolist() == [winner]


def test_a_tie_goes_to_the_lowest_class():
    train = np.array([[1, 0], [1, 0]], np.float32)
    assert knn.knn_predict(train, np.array([2, 1]), QUERY, 3, k=2).tolist() == [1]


def _reference_votes(train, labels, queries, num_classes, k, temperature):
    """eval_knn.py's vote written plainly: full similarity matrix, sorted neighbours, one loop per query."""
    sim = queries.astype(np.float64) @ train.T.astype(np.float64)
    out = np.zeros((len(queries), num_classes))
    for q in range(len(queries)):
        for j in np.argsort(-sim[q], kind="stable")[:k]:
            out[q, labels[j]] += math.exp(sim[q, j] / temperature)
    return out


def test_chunked_votes_equal_the_reference():
    rng = np.random.default_rng(0)
    unit = lambda x: (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)  # noqa: E731
    train, queries = unit(rng.normal(size=(300, 16))), unit(rng.normal(size=(50, 16)))
    labels = rng.integers(0, 5, size=300).astype(np.int32)
    want = _reference_votes(train, labels, queries, 5, 20, 0.07)
    for chunk in (16, 50, 1024):  # 16: four blocks, the last padded with 14 zero rows
        got = knn.knn_votes(train, labels, queries, 5, k=20, temperature=0.07, chunk=chunk)
        np.testing.assert_allclose(got, want, rtol=2e-5)
    assert (knn.knn_predict(train, labels, queries, 5, k=20, chunk=16) == want.argmax(1)).all()


@pytest.mark.parametrize("k, temperature, message", [
    (0, 0.07, "--k must be 1..4 (the train patches), got 0"),
    (5, 0.07, "--k must be 1..4 (the train patches), got 5"),
    (2, 0.0, "--temperature must be > 0, got 0.0"),
])
def test_bad_vote_settings_are_refused(k, temperature, message):
    with pytest.raises(knn.ProbeError, match=f"^{message}$".replace(".", r"\.").replace("(", r"\(")
                       .replace(")", r"\)")):
        knn.knn_votes(TRAIN, LABELS, QUERY, 3, k=k, temperature=temperature)


def test_random_backbone_is_the_one_train_run_initialises():
    config = vit.ViTConfig(depth=1)
    model = segmenter.SegmenterConfig(config, heads.HeadConfig("mlp", 7, dim=384))
    want = segmenter.init(jax.random.key(3), model)["backbone"]  # what train.run --init random --seed 3 uses
    params, got_config = knn.random_backbone(3, 1)
    assert got_config == config
    jax.tree.map(np.testing.assert_array_equal, params, want)


def test_features_are_unit_patch_tokens_of_labelled_patches():
    params, config = knn.random_backbone(0, 1)
    rng = np.random.default_rng(1)
    images = tuple(rng.integers(0, 256, size=(40, 40, 3), dtype=np.uint8) for _ in range(3))
    labels = [rng.integers(0, 4, size=(40, 40)).astype(np.int32) for _ in range(3)]
    labels[1][:20] = -1  # the top half ignored: at 32 px its patch rows 0 and 1 drop out
    split = Split("x", images, tuple(labels), ("a", "b", "c"))
    resized = np.stack([augment.resize(im, lab, 32)[0] for im, lab in zip(images, labels)])  # (3, 32, 32, 3)
    grid = np.asarray(knn.patch_features(params, resized, config))
    assert grid.shape == (3, 4, 4, 384)
    np.testing.assert_allclose(np.linalg.norm(grid, axis=-1), 1.0, rtol=1e-5)
    normalised = ((resized / 255.0 - preprocess.IMAGENET_MEAN) / preprocess.IMAGENET_STD).astype(np.float32)
    tokens = np.asarray(jax.jit(vit.patch_features, static_argnums=2)(params, normalised, config))  # before L2
    np.testing.assert_allclose(grid, tokens / np.linalg.norm(tokens, axis=-1, keepdims=True), atol=2e-5)
    loader = loader_lib.Loader(1)
    try:
        feats, got = knn.split_features(params, config, split, 32, loader, batch_size=2)
    finally:
        loader.close()
    targets = np.stack([augment.targets(lab, 32) for lab in labels])  # (3, 4, 4)
    keep = targets >= 0
    assert keep.sum() == 48 - 8 and feats.shape == (40, 384)
    np.testing.assert_array_equal(got, targets[keep])
    np.testing.assert_allclose(feats, grid[keep], atol=1e-6)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return synthetic_voc.write(tmp_path_factory.mktemp("voc") / "voc", size=32,
                               counts=(("train", 4), ("val", 1), ("test", 2)))


def _one_line(capsys):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_cli_writes_scores_after_the_run_record(data, tmp_path, capsys):
    out = tmp_path / "knn.json"
    argv = ["--backbone", "random", "--blocks", "1", "--data", str(data), "--resolution", "32", "--k", "5",
            "--json", str(out)]
    assert knn_probe.main(argv) == 0
    assert "mIoU" in capsys.readouterr().out
    rec = json.loads(out.read_text())
    assert list(rec)[:5] == list(run_record.RECORD_KEYS)
    assert rec["command"] == "python -m train.pretrain.knn_probe " + " ".join(argv)
    assert (rec["backbone"], rec["depth"], rec["seed"], rec["split"], rec["k"]) == ("random", 1, 0, "test", 5)
    res = rec["results"]
    # of each image's 4x4 patches, those centred on row or column 28 lie in the ignored 4-pixel border: 3x3 left
    assert (res["patches"], res["train_patches"]) == (2 * 9, 4 * 9)
    # the synthetic classes are flat colours: even random features find same-colour patches
    assert res["acc"] > 0.5 and 0 < res["miou"] <= res["f1"] <= 1
    assert knn_probe.main(argv) == 0  # its own JSON is replaced
    assert json.loads(out.read_text())["results"]["miou"] == res["miou"]  # deterministic


def test_a_foreign_json_is_not_replaced(data, tmp_path, capsys):
    out = tmp_path / "other.json"
    out.write_text('{"command": "python -m train.evaluate --run x"}\n')
    argv = ["--backbone", "random", "--blocks", "1", "--data", str(data), "--resolution", "32", "--json", str(out)]
    assert knn_probe.main(argv) == 2
    assert "is not a result written by python -m train.pretrain.knn_probe" in _one_line(capsys)
    assert out.read_text() == '{"command": "python -m train.evaluate --run x"}\n'


@pytest.mark.parametrize("change, message", [
    ({"--backbone": "missing_dir"}, "--backbone missing_dir: no such directory"),
    ({"--backbone": "DATA"}, "is not a vitjax backbone directory: meta.json is missing"),
    ({"--resolution": "100"}, "--resolution must be a positive multiple of 8, got 100"),
    ({"--split": "train"}, "--split train: the train split is the k-NN's reference set"),
    ({"--split": "nope"}, "split 'nope' is missing"),
    ({"--k": "37"}, "--k must be 1..36 (the train patches), got 37"),
    ({"--blocks": "13"}, "--blocks must be 1..12, got 13"),
])
def test_bad_input_is_one_line_and_exit_2(data, tmp_path, capsys, change, message):
    args = {"--backbone": "random", "--blocks": "1", "--data": str(data), "--resolution": "32",
            "--json": str(tmp_path / "k.json")}
    args |= {k: str(data) if v == "DATA" else (str(tmp_path / v) if v == "missing_dir" else v)
             for k, v in change.items()}
    assert knn_probe.main([x for kv in args.items() for x in kv]) == 2
    err = _one_line(capsys)
    assert err.startswith("knn_probe: error: ") and message in err.replace(str(tmp_path) + "/", ""), err
    assert not (tmp_path / "k.json").exists()
