"""The trained-model bundle: forward = backbone + head, save/load round trip, and refusals."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vitjax
from vitjax import heads, preprocess, segmenter, store, vit

CFG = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("linear", 3))


@pytest.fixture(scope="module")
def params():
    k1, k2 = jax.random.split(jax.random.key(0))
    return {"backbone": vit.init(k1, CFG.backbone), "head": heads.init(k2, CFG.head)}


def test_forward_is_backbone_then_head(params):
    images = np.random.default_rng(0).integers(0, 256, (2, 32, 48, 3), dtype=np.uint8)
    lp = segmenter.log_probs(params, jnp.asarray(images), CFG)
    assert lp.shape == (2, 4, 6, 3)
    feats = vit.patch_features(params["backbone"], preprocess.normalize_uint8(jnp.asarray(images)), CFG.backbone)
    np.testing.assert_array_equal(np.asarray(lp), np.asarray(heads.apply(params["head"], feats, CFG.head)))
    normalised = preprocess.normalize_uint8(jnp.asarray(images))  # float input is taken as already normalised
    np.testing.assert_array_equal(np.asarray(segmenter.log_probs(params, normalised, CFG)), np.asarray(lp))
    pred = segmenter.predict(params, jnp.asarray(images), CFG)
    np.testing.assert_array_equal(np.asarray(pred), np.asarray(lp).argmax(-1))


def test_save_load_round_trip(params, tmp_path, monkeypatch):
    run = tmp_path / "run"
    segmenter.save(run / "model", params, CFG, ("a", "b", "c"), 32, {"phase": "head"})
    for where in (run, run / "model"):  # a run directory or its model/ directory
        model = vitjax.load(where)
        assert model.config == CFG and model.class_names == ("a", "b", "c") and model.resolution == 32
        for a, b in zip(jax.tree.leaves(model.params), jax.tree.leaves(params)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    images = np.zeros((1, 40, 40, 3), np.uint8)
    assert model.predict(images).shape == (1, 5, 5)
    segmenter.save(run / "model", params, CFG, ("a", "b", "c"), 64, {})  # replaces the old one whole
    assert vitjax.load(run).resolution == 64
    assert sorted(p.name for p in run.iterdir()) == ["model"]
    monkeypatch.chdir(tmp_path)
    assert vitjax.load("run").resolution == 64  # a relative path, as users type it


def test_refusals(params, tmp_path):
    with pytest.raises(store.CheckpointFormatError, match="holds no trained model"):
        vitjax.load(tmp_path)
    segmenter.save(tmp_path / "m", params, CFG, ("a", "b", "c"), 32, {})
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta | {"format_version": 9}))
    with pytest.raises(store.CheckpointFormatError, match=r"unsupported format_version 9 \(this is v1\)"):
        vitjax.load(tmp_path / "m")
    meta["head"]["num_classes"] = 5  # the stored params have 3
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(store.CheckpointFormatError, match=r"3 class names for a head of 5 classes \(edited\?\)"):
        vitjax.load(tmp_path / "m")
    meta["class_names"] = list("abcde")  # names and config agree: the params' shapes are what is wrong
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(store.CheckpointFormatError, match=r"does not match model.json: mis-shaped 2 keys: "
                                                         r"head.0.bias \(3,\) \(expected \(5,\)\)"):
        vitjax.load(tmp_path / "m")
