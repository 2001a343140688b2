"""The JAX ViT-S/8: parameter counts, init, shapes, and numerical parity with the PyTorch reference."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PARITY

from vitjax import vit
from vitjax.execution import Execution

# The README's parity table: the same sizes, depths and bounds as `python -m convert.parity_report`.
SIZES = [(224, 224), (240, 240), (480, 480), (240, 320)]
DEPTHS = [1, 3, 12]


def test_exact_parameter_counts():
    assert vit.param_count(vit.param_shapes_as_arrays(vit.ViTConfig(depth=12))) == 21_670_272
    assert vit.param_count(vit.param_shapes_as_arrays(vit.ViTConfig(depth=3))) == 5_700_096
    assert vit.param_count(vit.param_shapes_as_arrays(vit.ViTConfig(depth=1))) == 2_151_168


def test_init_follows_dino():
    params = vit.init(jax.random.key(0), vit.ViTConfig(depth=2))
    assert vit.param_count(params) == vit.param_count(vit.param_shapes_as_arrays(vit.ViTConfig(depth=2)))
    blk = params["blocks"]["1"]
    assert abs(float(jnp.std(blk["mlp"]["fc1"]["kernel"])) - 0.02) < 5e-4
    assert abs(float(jnp.std(params["pos_embed"])) - 0.02) < 5e-4
    assert float(jnp.abs(blk["attn"]["qkv"]["bias"]).max()) == 0.0
    np.testing.assert_array_equal(np.asarray(blk["norm2"]["scale"]), 1.0)
    np.testing.assert_array_equal(np.asarray(params["norm"]["bias"]), 0.0)
    bound = 1 / np.sqrt(192)  # torch's default Conv2d init, which DINO keeps for the patch embedding
    kernel = np.asarray(params["patch_embed"]["proj"]["kernel"])
    assert kernel.max() <= bound and kernel.min() >= -bound and kernel.max() > 0.9 * bound


def test_shapes_and_truncation():
    config = vit.ViTConfig(depth=2)
    params = vit.init(jax.random.key(1), config)
    images = jnp.zeros((2, 48, 64, 3))
    tokens, attn = vit.apply_with_attention(params, images, config)
    assert tokens.shape == (2, 1 + 6 * 8, 384)
    assert attn.shape == (2, 6, 49, 49)
    np.testing.assert_allclose(np.asarray(attn.sum(-1)), 1.0, atol=1e-5)
    assert vit.patch_features(params, images, config).shape == (2, 6, 8, 384)
    np.testing.assert_array_equal(np.asarray(vit.apply(params, images, config)), np.asarray(tokens))


@pytest.mark.parametrize("shape", [(1, 50, 64, 3), (1, 48, 60, 3), (1, 48, 64), (1, 48, 64, 4)])
def test_bad_image_shape_is_refused(shape):
    config = vit.ViTConfig(depth=1)
    params = vit.init(jax.random.key(0), config)
    with pytest.raises(ValueError, match="multiples of 8|NHWC"):
        vit.apply(params, jnp.zeros(shape), config)


def test_config_is_validated():
    with pytest.raises(ValueError, match="depth must be 1..12"):
        vit.ViTConfig(depth=13)


@pytest.fixture(scope="module")
def converted(reference, tmp_path_factory):
    """{depth: (params, config)} through the real converter and loader."""
    from convert import parity_report

    return parity_report.converted_models(reference, tmp_path_factory.mktemp("bb"), DEPTHS)


@functools.partial(jax.jit, static_argnums=(2,))
def _apply_with_attention(params, images, config):
    return vit.apply_with_attention(params, images, config)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_parity_with_pytorch(size, reference, converted):
    from convert import parity_report

    h, w = size
    images = parity_report.parity_images(h, w)
    for depth in DEPTHS:
        tok_err, attn_err = parity_report.max_abs_diff(reference, *converted[depth], images)  # shapes checked
        PARITY[f"vit depth {depth:2d} {h}x{w} tokens"] = tok_err
        PARITY[f"vit depth {depth:2d} {h}x{w} last attention"] = attn_err
        assert tok_err <= 1e-4, (depth, tok_err)
        assert attn_err <= 1e-5, (depth, attn_err)


def test_parity_report_uses_the_tested_sizes_depths_and_bounds():
    pytest.importorskip("torch")
    from convert import parity_report

    assert list(parity_report.SIZES) == SIZES and list(parity_report.DEPTHS) == DEPTHS
    assert parity_report.BOUNDS["tokens"] == 1e-4 and parity_report.BOUNDS["attention"] == 1e-5


def test_peaked_attention_is_as_exact_as_torch_float32():
    """With qkv std 0.1 attention rows are nearly one-hot (max prob ~1) and the last attention of torch f32
    itself lands ~2.6e-5 from the float64 result at depth 3, so 1e-5 against torch f32 is below the float32
    noise floor there. What must hold instead: we are as close to the float64 truth as torch f32 is."""
    import copy

    import torch
    from convert.torch_reference import random_reference

    from convert import dino_names

    ref32 = random_reference(depth=12, seed=0, qkv_std=0.1)
    ref64 = copy.deepcopy(ref32).double()
    sd = {k: v.numpy() for k, v in ref32.state_dict().items()}
    images = np.random.default_rng(7).standard_normal((1, 3, 240, 240)).astype(np.float32)
    for depth in DEPTHS:
        config = vit.ViTConfig(depth=depth)
        tokens, attn = _apply_with_attention(
            dino_names.from_dino(sd, config), jnp.asarray(images.transpose(0, 2, 3, 1)), config
        )
        with torch.no_grad():
            t32, a32 = ref32(torch.from_numpy(images), n_blocks=depth)
            t64, a64 = ref64(torch.from_numpy(images).double(), n_blocks=depth)
        ours_t, ours_a = np.abs(np.asarray(tokens, np.float64) - t64.numpy()).max(), np.abs(
            np.asarray(attn, np.float64) - a64.numpy()
        ).max()
        torch_t, torch_a = (t32.double() - t64).abs().max().item(), (a32.double() - a64).abs().max().item()
        PARITY[f"peaked depth {depth:2d} 240 attention: ours vs f64"] = float(ours_a)
        PARITY[f"peaked depth {depth:2d} 240 attention: torch f32 vs f64"] = torch_a
        PARITY[f"peaked depth {depth:2d} 240 tokens: ours vs f64"] = float(ours_t)
        PARITY[f"peaked depth {depth:2d} 240 tokens: torch f32 vs f64"] = torch_t
        assert np.abs(np.asarray(tokens) - t32.numpy()).max() <= 1e-4
        assert ours_a <= 1.5 * torch_a + 1e-6, (depth, ours_a, torch_a)
        assert ours_t <= 1.5 * torch_t + 1e-6, (depth, ours_t, torch_t)


@pytest.mark.parametrize("size", [(480, 480), (240, 320)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_parity_without_attention_uses_chunked_path(size, reference, converted):
    """Without attention probabilities every block takes the query-chunked path (N > 256: several blocks)."""
    import torch

    h, w = size
    images = np.random.default_rng(h * 1000 + w).standard_normal((1, 3, h, w)).astype(np.float32)
    params, config = converted[3]
    chunk = Execution().attention_chunk  # the default execution
    assert chunk is not None and 1 + (h // 8) * (w // 8) > chunk
    with torch.no_grad():
        ref_tokens, _ = reference(torch.from_numpy(images), n_blocks=3)
    tokens = jax.jit(vit.apply, static_argnums=2)(params, jnp.asarray(images.transpose(0, 2, 3, 1)), config)
    err = float(np.abs(np.asarray(tokens) - ref_tokens.numpy()).max())
    PARITY[f"vit depth  3 {h}x{w} tokens (chunked attention)"] = err
    assert err <= 1e-4


def test_cls_attention_row_equals_the_full_matrix_row():
    config = vit.ViTConfig(depth=2)
    ex = Execution(attention_chunk=16)  # 1 + 48 tokens: the chunked path runs
    params = vit.init(jax.random.key(5), config)
    images = jax.random.normal(jax.random.key(6), (2, 48, 64, 3))
    tokens_full, full = vit.apply_with_attention(params, images, config, rows="full", execution=ex)
    tokens_cls, row = vit.apply_with_attention(params, images, config, rows="cls", execution=ex)
    assert row.shape == (2, 6, 49)
    np.testing.assert_allclose(np.asarray(row), np.asarray(full[:, :, 0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(tokens_cls), np.asarray(tokens_full), atol=1e-5)


def test_precomputed_pos_embed_gives_the_same_tokens():
    config = vit.ViTConfig(depth=1)
    params = vit.init(jax.random.key(7), config)
    images = jax.random.normal(jax.random.key(8), (1, 48, 64, 3))
    pos = vit.pos_embed_for(params, (6, 8), config)
    assert pos.shape == (1, 49, 384)
    np.testing.assert_array_equal(np.asarray(vit.apply(params, images, config, pos_embed=pos)),
                                  np.asarray(vit.apply(params, images, config)))
    with pytest.raises(ValueError, match=r"pos_embed has shape \(1, 49, 384\), a 8x8 grid needs \(1, 65, 384\)"):
        vit.apply(params, jnp.zeros((1, 64, 64, 3)), config, pos_embed=pos)
