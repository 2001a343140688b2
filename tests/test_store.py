"""vitjax/store.py through vit.save / vit.load: strict, torch-free reading of what the converter writes."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from vitjax import store, vit


@pytest.fixture()
def saved(tmp_path):
    config = vit.ViTConfig(depth=2)
    params = vit.init(jax.random.key(3), config)
    out = vit.save(tmp_path / "bb", params, config, {"file": "x.pth"})
    return out, params, config


def test_round_trip(saved):
    out, params, config = saved
    loaded, cfg = vit.load(out)
    assert cfg == config
    for k, v in vit.flatten(params).items():
        np.testing.assert_array_equal(np.asarray(vit.flatten(loaded)[k]), np.asarray(v))


def test_loads_without_torch(saved):
    """The robot side never imports torch: load and run with torch made unimportable."""
    out, _, _ = saved
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import jax.numpy as jnp\n"
        "from vitjax import vit\n"
        f"params, config = vit.load({str(out)!r})\n"
        "print(vit.patch_features(params, jnp.zeros((1, 16, 24, 3)), config).shape)\n"
        "assert 'torch' not in {m.split('.')[0] for m, v in sys.modules.items() if v is not None}\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "(1, 2, 3, 384)"


def test_missing_meta(tmp_path):
    (tmp_path / "d").mkdir()
    with pytest.raises(store.CheckpointFormatError, match="meta.json is missing"):
        vit.load(tmp_path / "d")


@pytest.mark.parametrize(
    "field, value, message",
    [("dropout", 0.1, r"unknown fields: \['dropout'\]"), ("depth", 3, r"missing 12 keys: blocks\.2\.")],
)
def test_config_in_meta_that_the_params_do_not_match(saved, field, value, message):
    out, _, _ = saved
    meta = json.loads((out / "meta.json").read_text())
    meta["config"][field] = value
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(store.CheckpointFormatError, match=message):
        vit.load(out)


def test_damaged_params_checkpoint(saved):
    out, _, _ = saved
    for f in (out / "params").rglob("*"):
        if f.is_file() and "manifest" in f.name:
            f.write_bytes(b"garbage")
    with pytest.raises(store.CheckpointFormatError, match="cannot read"):
        vit.load(out)


def test_relative_paths(saved, monkeypatch):
    """Users type relative paths (runs/backbone); orbax itself wants absolute ones."""
    out, _, config = saved
    monkeypatch.chdir(out.parent)
    assert vit.load(out.name)[1] == config
