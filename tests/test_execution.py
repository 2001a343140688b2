"""Architecture and execution apart: checkpoints hold no execution, old ones that do still load, and a loaded
model switches to bf16 with one argument, backbone and head alike."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vitjax
from vitjax import execution, heads, nav, segmenter, vit
from vitjax.execution import Execution

CFG = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("mlp", 4))


@pytest.fixture(scope="module")
def params():
    return segmenter.init(jax.random.key(0), CFG)


def test_execution_is_validated():
    with pytest.raises(ValueError, match="compute_dtype must be one of"):
        Execution(compute_dtype="float16")
    with pytest.raises(ValueError, match="precision must be one of"):
        Execution(precision="fast")
    with pytest.raises(ValueError, match="attention_chunk must be a positive int or None"):
        Execution(attention_chunk=0)
    with pytest.raises(TypeError, match="execution must be a vitjax.execution.Execution"):
        vit.apply({}, jnp.zeros((1, 8, 8, 3)), CFG.backbone, execution={"compute_dtype": "bfloat16"})


def test_checkpoints_record_no_execution(params, tmp_path):
    segmenter.save(tmp_path / "m", params, CFG, ("a", "b", "c", "d"), 32, {})
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    vit.save(tmp_path / "bb", params["backbone"], CFG.backbone, {})
    backbone_meta = json.loads((tmp_path / "bb" / "meta.json").read_text())
    for record in (meta["vit"], meta["head"], backbone_meta["config"]):
        assert not set(record) & set(execution.FIELDS), record


def test_old_checkpoints_with_execution_fields_load(params, tmp_path):
    segmenter.save(tmp_path / "m", params, CFG, ("a", "b", "c", "d"), 32, {})
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    meta["vit"] |= {"precision": None, "attention_chunk": 256, "compute_dtype": "bfloat16"}  # as written before
    meta["head"] |= {"precision": None}
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta))
    model = vitjax.load(tmp_path / "m")
    assert model.config == CFG and model.execution == Execution()  # a stored compute_dtype is not obeyed
    vit.save(tmp_path / "bb", params["backbone"], CFG.backbone, {})
    bb = json.loads((tmp_path / "bb" / "meta.json").read_text())
    bb["config"] |= {"precision": None, "attention_chunk": 256, "compute_dtype": None}
    (tmp_path / "bb" / "meta.json").write_text(json.dumps(bb))
    assert vit.load(tmp_path / "bb")[1] == CFG.backbone


def test_bf16_is_one_argument_and_covers_the_head(params, tmp_path):
    segmenter.save(tmp_path / "m", params, CFG, ("a", "b", "c", "d"), 32, {})
    f32 = vitjax.load(tmp_path / "m")
    bf16 = vitjax.load(tmp_path / "m", compute_dtype="bfloat16")
    assert bf16.execution == Execution(compute_dtype="bfloat16") == f32.with_execution(compute_dtype="bfloat16").execution
    images = np.random.default_rng(0).integers(0, 256, (1, 32, 32, 3), dtype=np.uint8)
    a, b = np.asarray(f32.log_probs(images)), np.asarray(bf16.log_probs(images))
    assert b.dtype == np.float32 and 0 < np.abs(a - b).max() < 0.1
    # The head alone follows the execution too: bf16 inputs change its output, float32 reproduces apply().
    feats = jax.random.normal(jax.random.key(1), (2, 3, 384))
    h32 = heads.apply(params["head"], feats, CFG.head)
    h16 = heads.apply(params["head"], feats, CFG.head, execution=Execution(compute_dtype="bfloat16"))
    assert 0 < float(jnp.abs(h32 - h16).max()) < 0.05
    pilot = nav.pilot(bf16, resolution=32)
    assert pilot.config.execution.compute_dtype == "bfloat16"
    assert pilot.params["model"]["head"]["0"]["kernel"].dtype == jnp.bfloat16
    assert nav.pilot(bf16, resolution=32, compute_dtype=None).config.execution == bf16.execution
