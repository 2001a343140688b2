"""DINO's bicubic position-embedding resize against torch's own F.interpolate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PARITY

from vitjax import pos_embed

torch = pytest.importorskip("torch")
from convert.parity_report import pos_embed_diff, pos_embed_values, torch_resize  # noqa: E402  (needs torch)


@pytest.mark.parametrize("grid", [(30, 30), (60, 60), (120, 120), (40, 30), (30, 40)])
def test_matches_torch_float32(grid):
    values = pos_embed_values()  # what `python -m convert.parity_report` measures for the README
    ours = np.asarray(jax.jit(pos_embed.interpolate_grid, static_argnums=1)(jnp.asarray(values), grid))
    assert ours.shape == (*grid, 64)
    ref32 = torch_resize(values, grid, torch.float32)
    ref64 = torch_resize(values.astype(np.float64), grid, torch.float64)
    err32, err64 = np.abs(ours - ref32).max(), np.abs(ours - ref64).max()
    assert pos_embed_diff(grid) == float(err32)
    PARITY[f"pos_embed {grid[0]}x{grid[1]} vs torch f32"] = float(err32)
    PARITY[f"pos_embed {grid[0]}x{grid[1]} vs torch f64"] = float(err64)
    assert err32 <= 3e-5
    assert err64 <= 1e-4


def test_jax_image_resize_is_not_dino():
    """Why we carry our own kernel: jax.image.resize samples by in/out size, without DINO's +0.1 shift."""
    values = np.random.default_rng(1).standard_normal((28, 28, 8)).astype(np.float32)
    naive = np.asarray(jax.image.resize(values, (60, 60, 8), "bicubic"))
    assert np.abs(naive - torch_resize(values, (60, 60), torch.float32)).max() > 1e-3


def test_interpolation_matrix_rows_sum_to_one():
    for size_factor in [(28, 30.1 / 28), (28, 60.1 / 28), (28, 14.1 / 28)]:
        m = pos_embed.torch_bicubic_matrix(*size_factor)
        np.testing.assert_allclose(m.sum(axis=1), 1.0, atol=1e-6)


def test_pretraining_grid_is_returned_unchanged():
    pe = jnp.asarray(np.random.default_rng(2).standard_normal((1, 785, 16)), jnp.float32)
    assert pos_embed.resize_pos_embed(pe, (28, 28), 28) is pe


def test_resize_keeps_cls_and_orders_rows_first():
    pe = np.random.default_rng(3).standard_normal((1, 785, 16)).astype(np.float32)
    out = np.asarray(pos_embed.resize_pos_embed(jnp.asarray(pe), (40, 30), 28))
    assert out.shape == (1, 1 + 40 * 30, 16)
    np.testing.assert_array_equal(out[0, 0], pe[0, 0])
    ref = torch_resize(pe[0, 1:].reshape(28, 28, 16), (40, 30), torch.float32).reshape(-1, 16)
    assert np.abs(out[0, 1:] - ref).max() <= 3e-5
