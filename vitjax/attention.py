"""Multi-head softmax attention, the one place the (N, N) score matrix is formed.

Callers pass q, k, v as (B, N, heads, head_dim) and get (B, N, heads, head_dim) back; softmax probabilities
(B, heads, N, N) are returned only on request (the last block, for attention maps). A memory-efficient
query-chunked path can replace `dense_attention` behind `multi_head_attention` without changing callers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def dense_attention(q, k, v, *, return_probs: bool, precision=None):
    """softmax(q k^T / sqrt(head_dim)) v, exactly as DINO's `Attention.forward` orders it.

    q, k, v: (B, N, H, Dh). Returns (out (B, N, H, Dh), probs (B, H, N, N) or None).
    """
    scale = q.shape[-1] ** -0.5  # 1/8 for head_dim 64: a power of two, so where it is applied is exact
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, precision=precision) * scale  # (B, H, N, N)
    probs = jax.nn.softmax(logits, axis=-1)
    out = jnp.einsum("bhqk,bkhd->bqhd", probs, v, precision=precision)
    return out, (probs if return_probs else None)


def multi_head_attention(q, k, v, *, return_probs: bool = False, precision=None):
    """The attention used by every block; see `dense_attention` for shapes."""
    return dense_attention(q, k, v, return_probs=return_probs, precision=precision)
