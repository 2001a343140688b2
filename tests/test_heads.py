"""Heads: shapes, torch.nn.Linear's default init, and parity with the same nn.Sequential in PyTorch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PARITY

from vitjax import heads


def test_param_names_and_shapes():
    p = heads.init(jax.random.key(0), heads.HeadConfig("mlp", num_classes=7))
    shapes = jax.tree.map(jnp.shape, p)
    assert shapes == {
        "0": {"kernel": (384, 200), "bias": (200,)},
        "2": {"kernel": (200, 100), "bias": (100,)},
        "4": {"kernel": (100, 7), "bias": (7,)},
    }
    lin = heads.init(jax.random.key(0), heads.HeadConfig("linear", num_classes=3))
    assert jax.tree.map(jnp.shape, lin) == {"0": {"kernel": (384, 3), "bias": (3,)}}


def test_init_is_torch_linear_default():
    p = heads.init(jax.random.key(1), heads.HeadConfig("mlp", num_classes=7))
    for name, fan_in in (("0", 384), ("2", 200), ("4", 100)):
        bound = 1 / np.sqrt(fan_in)
        for leaf in (p[name]["kernel"], p[name]["bias"]):
            a = np.asarray(leaf)
            assert a.max() <= bound and a.min() >= -bound
        k = np.asarray(p[name]["kernel"])
        assert abs(k.std() - bound / np.sqrt(3)) < 0.05 * bound  # std of U(-b, b)


@pytest.mark.parametrize("kind", ["mlp", "linear"])
def test_parity_with_torch_sequential(kind):
    torch = pytest.importorskip("torch")
    config = heads.HeadConfig(kind, num_classes=7)
    params = heads.init(jax.random.key(2), config)
    x = np.random.default_rng(0).normal(size=(2, 5, 6, 384)).astype(np.float32)
    layers = []
    for i, name in enumerate(config.layer_names):
        lin = torch.nn.Linear(*params[name]["kernel"].shape)
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(np.asarray(params[name]["kernel"]).T.copy()))
            lin.bias.copy_(torch.from_numpy(np.array(params[name]["bias"])))
        layers += [lin, torch.nn.ReLU()] if i < len(config.layer_names) - 1 else [lin]
    ref = torch.nn.Sequential(*layers, torch.nn.LogSoftmax(dim=-1))(torch.from_numpy(x)).detach().numpy()
    out = np.asarray(heads.apply(params, jnp.asarray(x), config))
    assert out.shape == (2, 5, 6, 7)
    err = float(np.abs(out - ref).max())
    PARITY[f"head {kind} log-probs"] = err
    assert err < 1e-5


def test_config_is_validated():
    with pytest.raises(ValueError, match="head kind must be one of"):
        heads.HeadConfig("conv")
    with pytest.raises(ValueError, match="at least 2 classes"):
        heads.HeadConfig("mlp", num_classes=1)
