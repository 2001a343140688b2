"""Multi-head softmax attention, the one place the score matrix is formed.

Callers pass q, k, v as (B, N, heads, head_dim) and get (B, N, heads, head_dim) back; softmax probabilities
(B, heads, N, N) are returned only on request (the last block, for attention maps).

Two paths with the same numbers (every query row is computed by the same operations):
- dense: one (B, heads, N, N) score matrix. Needed when the probabilities are returned.
- query-chunked: queries in blocks of `chunk` rows against all keys, one block at a time (`lax.map`), each
  block rematerialised in the backward pass; peak memory is (B, heads, chunk, N) instead of (B, heads, N, N)
  (at 960x960, 14,401 tokens: 88 MB instead of 5 GB per layer). The last block is zero-padded queries,
  whose rows are dropped: keys are never padded, so no masking is needed.
"""

from __future__ import annotations

import jax

from vitjax import matmul


def dense_attention(q, k, v, *, return_probs: bool, precision=None, dtype=None):
    """softmax(q k^T / sqrt(head_dim)) v, exactly as DINO's `Attention.forward` orders it.

    q: (B, Nq, H, Dh), k, v: (B, N, H, Dh). Returns (out (B, Nq, H, Dh), probs (B, H, Nq, N) or None).
    """
    scale = q.shape[-1] ** -0.5  # 1/8 for head_dim 64: a power of two, so where it is applied is exact
    logits = matmul.einsum("bqhd,bkhd->bhqk", q, k, precision=precision, dtype=dtype) * scale  # (B, H, Nq, N)
    probs = jax.nn.softmax(logits, axis=-1)
    out = matmul.einsum("bhqk,bkhd->bqhd", probs, v, precision=precision, dtype=dtype)
    return out, (probs if return_probs else None)


def chunked_attention(q, k, v, *, chunk: int, precision=None, dtype=None):
    """Query-chunked attention, equal to `dense_attention` row by row. q, k, v: (B, N, H, Dh).

    Works head-major ((B, H, N, Dh), transposed once outside the loop) so each block is two plain batched
    matmuls: 1.5x faster than transposing inside every block (14,401 tokens: 6.7 s vs 9.8 s per layer here)."""
    b, n, h, d = q.shape
    scale = d**-0.5
    qh, kh, vh = (x.transpose(0, 2, 1, 3) for x in (q, k, v))  # (B, H, N, Dh)
    n_chunks = -(-n // chunk)
    qp = jax.numpy.pad(qh, ((0, 0), (0, 0), (0, n_chunks * chunk - n), (0, 0)))
    qc = qp.reshape(b, h, n_chunks, chunk, d).transpose(2, 0, 1, 3, 4)  # (n_chunks, B, H, chunk, Dh)

    @jax.checkpoint  # backward recomputes each block's scores instead of storing all of them
    def block(qi):
        logits = matmul.einsum("bhqd,bhkd->bhqk", qi, kh, precision=precision, dtype=dtype) * scale
        return matmul.einsum("bhqk,bhkd->bhqd", jax.nn.softmax(logits, axis=-1), vh, precision=precision,
                             dtype=dtype)

    out = jax.lax.map(block, qc)  # (n_chunks, B, H, chunk, Dh)
    return out.transpose(1, 0, 3, 2, 4).reshape(b, n_chunks * chunk, h, d)[:, :n]


def multi_head_attention(q, k, v, *, return_probs: bool = False, chunk: int | None = None, precision=None,
                         dtype=None):
    """The attention every block uses: chunked when `chunk` is set, the sequence is longer than it, and no
    probabilities are asked for; dense otherwise. See `dense_attention` for shapes."""
    if chunk and q.shape[1] > chunk and not return_probs:
        return chunked_attention(q, k, v, chunk=chunk, precision=precision, dtype=dtype), None
    return dense_attention(q, k, v, return_probs=return_probs, precision=precision, dtype=dtype)
