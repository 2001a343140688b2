"""cv2.resize(uint8 image, interpolation=INTER_LINEAR) in JAX, so resizing runs inside a jitted function.

OpenCV samples output pixel d at x = (d + 0.5) * in / out - 0.5 with two taps floor(x), floor(x) + 1
(clamped at the borders, where the fraction is set to 0), for down- and up-scaling alike (no area
averaging). Its uint8 path quantises the fractions to 11 bits (2048ths), sums the horizontal pass in
int32, and its SIMD vertical pass computes ((b0 * (S0 >> 4)) >> 16) + ((b1 * (S1 >> 4)) >> 16) + 2) >> 2.
We do the same integer arithmetic with gathers (two taps, no matmul): equal to OpenCV at 240x240 and
480x480 from 640x480, within one grey level on < 0.1% of pixels when upscaling (tests/test_image_resize.py).
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

COEF_ONE = 2048  # INTER_RESIZE_COEF_SCALE: 11-bit weights


@functools.lru_cache(maxsize=64)
def linear_taps(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(index0, index1, weight0, weight1) per output pixel along one axis; weights in 2048ths (int32)."""
    scale = in_size / out_size
    fx = ((np.arange(out_size) + 0.5) * scale - 0.5).astype(np.float32)
    sx = np.floor(fx).astype(np.int32)
    frac = fx - sx
    low = sx < 0
    frac[low], sx[low] = 0.0, 0
    high = sx >= in_size - 1
    frac[high], sx[high] = 0.0, in_size - 1
    w1 = np.round(frac * COEF_ONE).astype(np.int32)
    return sx, np.minimum(sx + 1, in_size - 1).astype(np.int32), (COEF_ONE - w1).astype(np.int32), w1


def resize_linear(image, size: tuple[int, int]):
    """(H, W, C) uint8 -> (h, w, C) uint8, like cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)."""
    h_in, w_in = image.shape[-3], image.shape[-2]
    x0, x1, a0, a1 = linear_taps(w_in, size[1])
    y0, y1, b0, b1 = linear_taps(h_in, size[0])
    src = image.astype(jnp.int32)
    # Horizontal pass, exact in int32: (H, w, C), values <= 255 * 2048.
    rows = jnp.take(src, x0, axis=-2) * a0[:, None] + jnp.take(src, x1, axis=-2) * a1[:, None]
    s0, s1 = jnp.take(rows, y0, axis=-3), jnp.take(rows, y1, axis=-3)  # (h, w, C)
    b0, b1 = b0[:, None, None], b1[:, None, None]
    out = (((b0 * (s0 >> 4)) >> 16) + ((b1 * (s1 >> 4)) >> 16) + 2) >> 2
    return jnp.clip(out, 0, 255).astype(jnp.uint8)
