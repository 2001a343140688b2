"""The Flax ViT module: its parameter tree is the converter's, it equals the functional forward bit for bit,
it tabulates, it sows its intermediates, and it composes inside a user's own Flax module."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from convert import dino_names
from vitjax import attention, heads, layers, matmul, pos_embed, segmenter, vit
from vitjax.execution import Execution

# DINO's names, spelled out here (not read from the code under test): the module must produce exactly these.
BLOCK_LEAVES = {
    "norm1.scale": (384,), "norm1.bias": (384,), "attn.qkv.kernel": (384, 1152), "attn.qkv.bias": (1152,),
    "attn.proj.kernel": (384, 384), "attn.proj.bias": (384,), "norm2.scale": (384,), "norm2.bias": (384,),
    "mlp.fc1.kernel": (384, 1536), "mlp.fc1.bias": (1536,), "mlp.fc2.kernel": (1536, 384), "mlp.fc2.bias": (384,),
}


def expected_leaves(depth):
    out = {"cls_token": (1, 1, 384), "pos_embed": (1, 785, 384), "patch_embed.proj.kernel": (8, 8, 3, 384),
           "patch_embed.proj.bias": (384,), "norm.scale": (384,), "norm.bias": (384,)}
    for i in range(depth):
        out |= {f"blocks.{i}.{k}": s for k, s in BLOCK_LEAVES.items()}
    return out


def _structure(tree):
    return {k: (tuple(v.shape), np.dtype(v.dtype)) for k, v in vit.flatten(tree).items()}


@pytest.mark.parametrize("depth", [1, 3, 12])
def test_module_init_is_the_converters_tree(depth, reference):
    config = vit.ViTConfig(depth=depth)
    params = vit.VisionTransformer(config).init(jax.random.key(0), jnp.zeros((1, 16, 24, 3)))["params"]
    sd = {k: v.numpy() for k, v in reference.state_dict().items()}
    converted = dino_names.from_dino(sd, config)
    assert jax.tree.structure(params) == jax.tree.structure(jax.tree.map(jnp.asarray, converted))
    assert _structure(params) == _structure(converted)
    assert {k: s for k, (s, _) in _structure(params).items()} == expected_leaves(depth)
    assert {d for _, d in _structure(params).values()} == {np.dtype(np.float32)}


def _reference_forward(p, x, cfg):
    """The ViT written once more as plain functions of (params, images), from the same primitives the module
    uses (matmul.einsum, attention.multi_head_attention, the torch-exact pos_embed resize)."""
    def dense(q, y):
        return matmul.einsum("...i,io->...o", y, q["kernel"]) + q["bias"]

    def norm(q, y):
        centred = y - y.mean(-1, keepdims=True)
        return centred * jax.lax.rsqrt((centred * centred).mean(-1, keepdims=True) + cfg.ln_eps) * q["scale"] + q["bias"]

    b, h, w, _ = x.shape
    gh, gw = h // 8, w // 8
    patches = x.reshape(b, gh, 8, gw, 8, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, gh, gw, 192)
    proj = p["patch_embed"]["proj"]
    emb = matmul.einsum("bhwk,kd->bhwd", patches, proj["kernel"].reshape(192, 384)) + proj["bias"]
    cls = jnp.broadcast_to(p["cls_token"], (b, 1, 384))
    t = jnp.concatenate([cls, emb.reshape(b, gh * gw, 384)], 1) + pos_embed.resize_pos_embed(p["pos_embed"], (gh, gw), 28)
    for i in range(cfg.depth):
        q = p["blocks"][str(i)]
        qkv = dense(q["attn"]["qkv"], norm(q["norm1"], t)).reshape(b, -1, 3, 6, 64)
        a, _ = attention.multi_head_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], chunk=256)
        t = t + dense(q["attn"]["proj"], a.reshape(b, -1, 384))
        t = t + dense(q["mlp"]["fc2"], layers.gelu(dense(q["mlp"]["fc1"], norm(q["norm2"], t))))
    return norm(p["norm"], t)


@pytest.mark.parametrize("size", [(240, 240), (240, 320)], ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("depth", [1, 3])
def test_apply_equals_the_functional_forward_bit_for_bit(depth, size):
    config = vit.ViTConfig(depth=depth)
    rng = np.random.default_rng(depth)
    params = vit.unflatten({k: (rng.standard_normal(s) * 0.05 + k.endswith("scale")).astype(np.float32)
                            for k, s in expected_leaves(depth).items()})
    x = jnp.asarray(np.random.default_rng(1).standard_normal((1, *size, 3)).astype(np.float32))
    module = jax.jit(lambda p, x: vit.VisionTransformer(config).apply({"params": p}, x))(params, x)
    functional = jax.jit(vit.apply, static_argnums=2)(params, x, config)
    reference = jax.jit(_reference_forward, static_argnums=2)(params, x, config)
    np.testing.assert_array_equal(np.asarray(module), np.asarray(reference))
    np.testing.assert_array_equal(np.asarray(functional), np.asarray(reference))


def test_tabulate_counts_the_parameters():
    table = vit.VisionTransformer(vit.ViTConfig(depth=3)).tabulate(
        jax.random.key(0), jnp.zeros((1, 16, 16, 3)), compute_flops=False, console_kwargs={"width": 200})
    assert "Total Parameters: 5,700,096" in table
    for name in ("patch_embed", "blocks", "qkv", "fc2", "norm"):
        assert name in table


def test_intermediates_are_sown():
    config = vit.ViTConfig(depth=2)
    params = vit.init(jax.random.key(1), config)
    x = jax.random.normal(jax.random.key(2), (1, 32, 40, 3))
    model = vit.VisionTransformer(config, Execution(attention_chunk=8))
    tokens, state = model.apply({"params": params}, x, keep_attention="full", mutable=["intermediates"])
    sown = state["intermediates"]["blocks"]
    assert [sown[str(i)]["tokens"][0].shape for i in range(2)] == [(1, 21, 384)] * 2
    assert "attn" not in sown["0"] and sown["1"]["attn"]["attention"][0].shape == (1, 6, 21, 21)
    _, attn = vit.apply_with_attention(params, x, config)
    np.testing.assert_array_equal(np.asarray(sown["1"]["attn"]["attention"][0]), np.asarray(attn))
    # Without a mutable collection nothing is kept and the tokens are the same.
    np.testing.assert_array_equal(np.asarray(model.apply({"params": params}, x)), np.asarray(tokens))
    with pytest.raises(ValueError, match="keep_attention must be one of"):
        model.apply({"params": params}, x, keep_attention="last")


def test_deprecated_return_attention_still_works():
    config = vit.ViTConfig(depth=1)
    params = vit.init(jax.random.key(3), config)
    x = jnp.zeros((1, 16, 16, 3))
    with pytest.warns(DeprecationWarning, match="apply_with_attention"):
        tokens, attn = vit.apply(params, x, config, return_attention=True)
    assert attn.shape == (1, 6, 5, 5) and tokens.shape == (1, 5, 384)


class UserModel(nn.Module):
    """What a Flax user writes: our backbone as a submodule of their own model."""

    @nn.compact
    def __call__(self, x):
        tokens = vit.VisionTransformer(vit.ViTConfig(depth=1), name="encoder")(x)
        return nn.Dense(3, name="classifier")(tokens[:, 0])


def test_the_module_composes_in_user_flax_code():
    x = jnp.zeros((2, 16, 16, 3))
    variables = UserModel().init(jax.random.key(4), x)
    assert set(variables["params"]) == {"encoder", "classifier"}
    assert _structure(variables["params"]["encoder"]).keys() == expected_leaves(1).keys()
    assert UserModel().apply(variables, x).shape == (2, 3)


def test_segmenter_module_is_backbone_then_head():
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("mlp", 5))
    images = jnp.asarray(np.random.default_rng(0).integers(0, 256, (1, 24, 32, 3), dtype=np.uint8))
    variables = segmenter.PatchSegmenter(cfg).init(jax.random.key(5), images)
    assert set(variables["params"]) == {"backbone", "head"}
    assert vit.param_shapes(cfg.backbone) == jax.tree.map(jnp.shape, variables["params"]["backbone"])
    assert heads.param_shapes(cfg.head) == jax.tree.map(jnp.shape, variables["params"]["head"])
    lp = segmenter.PatchSegmenter(cfg).apply(variables, images)
    np.testing.assert_array_equal(np.asarray(lp), np.asarray(segmenter.log_probs(variables["params"], images, cfg)))
    assert lp.shape == (1, 3, 4, 5)


def test_gelu_is_torchs_exact_gelu_value_and_gradient():
    """layers.gelu (the erf form torch uses) against torch.nn.functional.gelu, and its gradient against jax.nn.gelu's
    exact form (erfc): the same function, computed the faster way on XLA:CPU."""
    torch = pytest.importorskip("torch")
    x = np.linspace(-12.0, 12.0, 20001, dtype=np.float32)
    ref = torch.nn.functional.gelu(torch.from_numpy(x.copy())).numpy()
    assert np.abs(np.asarray(layers.gelu(jnp.asarray(x))) - ref).max() <= 2e-6
    ours = jax.vmap(jax.grad(layers.gelu))(jnp.asarray(x))
    theirs = jax.vmap(jax.grad(lambda y: jax.nn.gelu(y, approximate=False)))(jnp.asarray(x))
    assert np.abs(np.asarray(ours) - np.asarray(theirs)).max() <= 1e-5
