"""DINO's position-embedding resize, reproduced exactly without torch.

DINO (`VisionTransformer.interpolate_pos_encoding`) resizes the 28x28 patch part of `pos_embed` with
`F.interpolate(mode="bicubic", scale_factor=((gh + 0.1) / 28, (gw + 0.1) / 28))` and keeps the CLS part; when
the grid is already 28x28 it returns `pos_embed` unchanged. Because a scale factor is passed, torch samples
source positions with `1 / scale_factor` (not in/out size): the `+ 0.1` moves every sample, so this is not the
same as resizing to (gh, gw) and `jax.image.resize` is off by ~1e-2.

Torch's CPU kernel (float32, align_corners=False): for output index i,
    x = float32(1 / scale) * (i + 0.5) - 0.5,  x0 = floor(x),  t = clamp(x - x0, 0, 1),
taps x0-1..x0+2 clamped to [0, in-1], Keys cubic weights with A = -0.75. We build that as a dense (out, in)
matrix per axis on the host (shapes are static) and apply it as two small matmuls, width first like torch.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

_A = np.float32(-0.75)  # torch's bicubic coefficient


def _cubic_near(x):  # |x| <= 1
    return ((_A + 2) * x - (_A + 3)) * x * x + 1


def _cubic_far(x):  # 1 < |x| < 2
    return ((_A * x - 5 * _A) * x + 8 * _A) * x - 4 * _A


@functools.lru_cache(maxsize=64)
def torch_bicubic_matrix(in_size: int, scale_factor: float) -> np.ndarray:
    """(out, in) float32 matrix M with M @ v == torch's 1-D bicubic resize of v by `scale_factor`.

    out = floor(in * scale_factor), as `F.interpolate` computes it in Python doubles.
    """
    out_size = int(np.floor(in_size * scale_factor))
    scale = np.float32(1.0 / scale_factor)  # torch: static_cast<float>(1.0 / scale)
    dst = np.arange(out_size, dtype=np.float32)
    real = scale * (dst + np.float32(0.5)) - np.float32(0.5)  # float32 arithmetic, like the kernel
    x0 = np.minimum(np.floor(real).astype(np.int64), in_size - 1)
    t = np.clip(real - x0.astype(np.float32), np.float32(0), np.float32(1))
    weights = (_cubic_far(t + 1), _cubic_near(t), _cubic_near(1 - t), _cubic_far(2 - t))
    m = np.zeros((out_size, in_size), np.float32)
    rows = np.arange(out_size)
    for tap, w in enumerate(weights):
        cols = np.clip(x0 + tap - 1, 0, in_size - 1)
        np.add.at(m, (rows, cols), w.astype(np.float32))
    return m


def dino_scale_factors(grid: tuple[int, int], src_grid: int) -> tuple[float, float]:
    """DINO's (rows, cols) scale factors for a (gh, gw) patch grid; the +0.1 avoids a floor() rounding error."""
    gh, gw = grid
    return ((gh + 0.1) / src_grid, (gw + 0.1) / src_grid)


def interpolate_grid(grid_values: jax.Array, grid: tuple[int, int]) -> jax.Array:
    """Torch-exact bicubic resize of (S, S, D) values to (gh, gw, D) with DINO's scale factors."""
    src = grid_values.shape[0]
    sy, sx = dino_scale_factors(grid, src)
    my = torch_bicubic_matrix(src, sy)  # (gh, S)
    mx = torch_bicubic_matrix(src, sx)  # (gw, S)
    if my.shape[0] != grid[0] or mx.shape[0] != grid[1]:  # cannot happen with the +0.1; guards edits
        raise AssertionError(f"resize gave {(my.shape[0], mx.shape[0])}, wanted {grid}")
    hi = jax.lax.Precision.HIGHEST  # tiny matmuls: keep them f32-exact on every backend
    tmp = jnp.einsum("xs,ysd->yxd", mx, grid_values, precision=hi)  # (S, gw, D): along width first
    return jnp.einsum("ys,sxd->yxd", my, tmp, precision=hi)  # (gh, gw, D)


def resize_pos_embed(pos_embed: jax.Array, grid: tuple[int, int], src_grid: int) -> jax.Array:
    """(1, 1 + S*S, D) position embedding -> (1, 1 + gh*gw, D) for a (gh, gw) patch grid, as DINO does."""
    gh, gw = grid
    if (gh, gw) == (src_grid, src_grid):  # DINO: `if npatch == N and w == h: return self.pos_embed`
        return pos_embed
    d = pos_embed.shape[-1]
    patch = pos_embed[0, 1:].reshape(src_grid, src_grid, d)
    resized = interpolate_grid(patch, grid).reshape(1, gh * gw, d)
    return jnp.concatenate([pos_embed[:, :1], resized], axis=1)
