"""CLS-token attention maps of the last block, the paper's visualisation of what each head looks at."""

from __future__ import annotations

import jax.numpy as jnp


def cls_attention_maps(attn, grid: tuple[int, int], patch_size: int = 8):
    """attn (B, heads, 1 + N, 1 + N), or its CLS row (B, heads, 1 + N) -> (B, heads, gh * 8, gw * 8): the CLS
    row over the patches, upsampled x8 by repetition (nearest), as the authors displayed it."""
    b, heads = attn.shape[:2]
    gh, gw = grid
    row = attn[:, :, 0] if attn.ndim == 4 else attn  # (B, heads, 1 + N)
    cls_row = row[:, :, 1:].reshape(b, heads, gh, gw)  # (B, heads, gh, gw)
    return jnp.repeat(jnp.repeat(cls_row, patch_size, axis=2), patch_size, axis=3)
