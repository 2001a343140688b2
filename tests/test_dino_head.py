"""DINO's projection head: names and shapes, initialisation, and the forward pass against the PyTorch DINOHead."""

import jax
import numpy as np
import pytest
from conftest import PARITY

from vitjax import dino_head, param_tree


def test_names_and_shapes_mirror_dino():
    shapes = param_tree.flatten(dino_head.param_shapes(dino_head.DINOHeadConfig()))
    assert shapes == {"mlp.0.kernel": (384, 2048), "mlp.0.bias": (2048,), "mlp.2.kernel": (2048, 2048),
                      "mlp.2.bias": (2048,), "mlp.4.kernel": (2048, 256), "mlp.4.bias": (256,),
                      "last_layer.weight_g": (65536, 1), "last_layer.weight_v": (65536, 256)}
    with pytest.raises(ValueError, match="nlayers must be >= 2"):
        dino_head.DINOHeadConfig(nlayers=1)


def test_init_follows_dino():
    params = dino_head.init(jax.random.key(0), dino_head.DINOHeadConfig(in_dim=64, out_dim=512))
    np.testing.assert_array_equal(params["last_layer"]["weight_g"], 1.0)
    assert abs(float(np.std(params["mlp"]["2"]["kernel"])) - 0.02) < 5e-4
    np.testing.assert_array_equal(params["mlp"]["4"]["bias"], 0.0)
    v = np.asarray(params["last_layer"]["weight_v"])
    assert v.max() <= 1 / 16 and v.min() >= -1 / 16 and v.max() > 0.9 / 16  # torch's Linear init, fan_in 256


@pytest.mark.parametrize("norm_last_layer", [True, False])
def test_forward_and_gradients_match_pytorch(norm_last_layer):
    torch = pytest.importorskip("torch")
    from convert import dino_export
    from convert.torch_dino_reference import DINOHead

    torch.manual_seed(0)
    cfg = dino_head.DINOHeadConfig(in_dim=24, out_dim=40, hidden_dim=32, bottleneck_dim=8,
                                   norm_last_layer=norm_last_layer)
    ref = DINOHead(24, 40, 32, 8, norm_last_layer)
    with torch.no_grad():
        ref.last_layer.weight_g.mul_(1.5)  # a weight_g != 1 must be applied, not assumed
    params = dino_export.head_from_dino({k: v.detach().numpy() for k, v in ref.state_dict().items()}, cfg)
    x = np.random.default_rng(0).normal(size=(5, 24)).astype(np.float32)
    out_ref = ref(torch.from_numpy(x))
    out = dino_head.apply(params, x, cfg)
    diff = float(np.abs(np.asarray(out) - out_ref.detach().numpy()).max())
    assert diff < 1e-6
    PARITY["dino head: forward"] = diff
    out_ref.square().sum().backward()
    grads = jax.grad(lambda p: (dino_head.apply(p, x, cfg) ** 2).sum())(params)
    g_ref = {k: p.grad.numpy() for k, p in ref.named_parameters() if p.grad is not None}
    g_ours = dino_export.head_to_dino(grads)
    assert ("last_layer.weight_g" in g_ref) == (not norm_last_layer)
    if norm_last_layer:  # frozen in DINO (requires_grad False): no gradient here either
        np.testing.assert_array_equal(g_ours["last_layer.weight_g"], 0.0)
    for name, g in g_ref.items():
        scale = float(np.abs(g).max())  # float32 sums of ~10 terms: compare relative to the tensor's scale
        assert float(np.abs(g_ours[name] - g).max()) < 1e-5 * scale, name
    for name, value in dino_export.head_to_dino(params).items():  # the names are a round trip
        np.testing.assert_array_equal(value, ref.state_dict()[name].numpy())
