"""Multi-head softmax attention, the one place the score matrix is formed.

Callers pass q, k, v as (B, N, heads, head_dim) and get (B, N, heads, head_dim) back; softmax probabilities
(B, heads, N, N) are returned only on request (the last block, for attention maps).

Both paths work head-major ((B, H, N, Dh), transposed once) so every score block is two plain batched
matmuls, and fold the 1/sqrt(head_dim) scale into q (1/8 for head_dim 64: a power of two, so the scores are
bit-for-bit those of DINO's `(q @ k^T) * scale`):
- dense: one (B, H, N, N) score matrix. Needed when the probabilities are returned.
- query-chunked: queries in equal blocks of at most `chunk` rows against all keys, one block at a time
  (`lax.map`); peak memory is (B, H, chunk, N) instead of (B, H, N, N) (at 960x960, 14,401 tokens: 88 MB
  instead of 5 GB per layer). Blocks are balanced (3,601 tokens with chunk 256: 15 blocks of 241, not 14 of 256
  and a nearly empty one); the last block is zero-padded queries whose rows are dropped. Keys are never
  padded, so no masking is needed. Its gradient is a hand-written flash-attention backward (`_chunked_bwd`):
  the forward keeps only the output and each row's log-sum-exp, the backward recomputes one block of
  probabilities at a time, instead of autodiff through `jax.checkpoint`ed blocks, which recomputes the whole
  forward of every block and keeps more of it (tests/test_attention.py checks it against autodiff).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from vitjax import matmul
from vitjax.kernels import attention_ffi

FUSED_BACKWARD_CHUNK = 256  # query rows per block of the fused kernel's JAX backward


def _heads_first(x):
    return x.transpose(0, 2, 1, 3)  # (B, N, H, Dh) <-> (B, H, N, Dh)


def dense_attention(q, k, v, *, return_probs: bool, precision=None, dtype=None):
    """softmax(q k^T / sqrt(head_dim)) v for all queries at once (normalised after the matmul, exactly as one
    block of the chunked path, so asking for the probabilities does not change the output).

    q: (B, Nq, H, Dh), k, v: (B, N, H, Dh). Returns (out (B, Nq, H, Dh), probs (B, H, Nq, N) or None).
    """
    qh, kh, vh = _heads_first(q) * q.shape[-1] ** -0.5, _heads_first(k), _heads_first(v)
    out, probs = _block_forward(qh, kh, vh, precision, dtype, return_probs=return_probs)
    return _heads_first(out), probs


def balanced_blocks(n: int, chunk: int) -> tuple[int, int]:
    """(number of blocks, rows per block) for n queries in blocks of at most `chunk` rows."""
    n_blocks = -(-n // chunk)
    return n_blocks, -(-n // n_blocks)


def to_blocks(x, n_blocks, size):
    """(B, H, N, ...) -> (n_blocks, B, H, size, ...) along the query axis, zero-padded at the end."""
    b, h, n, *rest = x.shape
    x = jnp.pad(x, [(0, 0), (0, 0), (0, n_blocks * size - n)] + [(0, 0)] * len(rest))
    return jnp.moveaxis(x.reshape(b, h, n_blocks, size, *rest), 2, 0)


def _from_blocks(x, n):
    """(n_blocks, B, H, size, ...) -> (B, H, n, ...), padding dropped."""
    nb, b, h, size, *rest = x.shape
    return jnp.moveaxis(x, 0, 2).reshape(b, h, nb * size, *rest)[:, :, :n]


def _block_forward(qi, kh, vh, precision, dtype, return_probs=False):
    """One query block, already scaled: (B, H, C, Dh) -> (out (B, H, C, Dh), log-sum-exp (B, H, C)), or with
    `return_probs` (out, softmax probabilities (B, H, C, N))."""
    logits = matmul.einsum("bhqd,bhkd->bhqk", qi, kh, precision=precision, dtype=dtype)  # (B, H, C, N)
    m = jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
    e = jnp.exp(logits - m)
    s = jnp.sum(e, axis=-1, keepdims=True)
    # Normalising after the matmul divides (C, Dh) values instead of (C, N) (N >> Dh); its rounding error stays
    # close to that of softmax-then-matmul (tests/test_attention.py bounds both against float64).
    out = matmul.einsum("bhqk,bhkd->bhqd", e, vh, precision=precision, dtype=dtype) / s
    if return_probs:
        return out, e / s
    return out, (m + jnp.log(s))[..., 0]


def _chunked_heads(qh, kh, vh, chunk, precision, dtype):
    """Head-major, q already scaled: (B, H, N, Dh) x3 -> (out (B, H, N, Dh), lse (B, H, N))."""
    n = qh.shape[2]
    n_blocks, size = balanced_blocks(n, chunk)
    if n_blocks == 1:
        return _block_forward(qh, kh, vh, precision, dtype)
    out, lse = jax.lax.map(lambda qi: _block_forward(qi, kh, vh, precision, dtype), to_blocks(qh, n_blocks, size))
    return _from_blocks(out, n), _from_blocks(lse, n)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def _chunked(qh, kh, vh, chunk, precision, dtype):
    return _chunked_heads(qh, kh, vh, chunk, precision, dtype)[0]


def _chunked_fwd(qh, kh, vh, chunk, precision, dtype):
    out, lse = _chunked_heads(qh, kh, vh, chunk, precision, dtype)
    return out, (qh, kh, vh, out, lse)


def _chunked_bwd(chunk, precision, dtype, residuals, d_out):
    """Flash-attention backward, one query block at a time. With P = softmax(S), S = q k^T:
    dP = dO v^T, dS = P * (dP - rowsum(dO * O)), dq = dS k, dk = sum over blocks of dS^T q, dv = sum of P^T dO.
    Padded query rows have q = 0 and dO = 0, so they add nothing to dk and dv."""
    qh, kh, vh, out, lse = residuals
    n = qh.shape[2]
    n_blocks, size = balanced_blocks(n, chunk)
    delta = jnp.sum(d_out * out, axis=-1)  # (B, H, N)
    mm = functools.partial(matmul.einsum, precision=precision, dtype=dtype)

    def block(carry, xs):
        dk, dv = carry
        qi, doi, lsei, deltai = xs  # (B, H, C, Dh), (B, H, C, Dh), (B, H, C), (B, H, C)
        # Scores are formed key-major, (B, H, N, C): then dk and dv are plain matmuls and only dq contracts
        # over the leading axis (no transposed copies of the (N, C) blocks). The barriers keep XLA from recomputing
        # the exponentials inside each of the matmuls that read them.
        pt = jax.lax.optimization_barrier(jnp.exp(mm("bhkd,bhqd->bhkq", kh, qi) - lsei[:, :, None, :]))
        dpt = mm("bhkd,bhqd->bhkq", vh, doi)
        dst = jax.lax.optimization_barrier(pt * (dpt - deltai[:, :, None, :]))  # dS^T
        dqi = mm("bhkq,bhkd->bhqd", dst, kh)
        return (dk + mm("bhkq,bhqd->bhkd", dst, qi), dv + mm("bhkq,bhqd->bhkd", pt, doi)), dqi

    zeros = jnp.zeros_like(kh)
    if n_blocks == 1:
        (dk, dv), dq = block((zeros, zeros), (qh, d_out, lse, delta))
        return dq, dk, dv
    xs = tuple(to_blocks(x, n_blocks, size) for x in (qh, d_out, lse, delta))
    (dk, dv), dq = jax.lax.scan(block, (zeros, zeros), xs)
    return _from_blocks(dq, n), dk, dv


_chunked.defvjp(_chunked_fwd, _chunked_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _fused(qh, kh, vh, dtype):
    return attention_ffi.forward(qh, kh, vh, dtype)[0]


def _fused_fwd(qh, kh, vh, dtype):
    out, lse = attention_ffi.forward(qh, kh, vh, dtype)
    return out, (qh, kh, vh, out, lse)


def _fused_bwd(dtype, residuals, d_out):
    return _chunked_bwd(FUSED_BACKWARD_CHUNK, None, dtype, residuals, d_out)


_fused.defvjp(_fused_fwd, _fused_bwd)


def fused_attention(q, k, v, dtype=None):
    """The C++ kernel's attention (vitjax/kernels/attention_cpu.cc, CPU), equal to `dense_attention` row by row
    within float32 rounding; dtype="bfloat16": q, k and v rounded to bf16 first (the bf16 matmuls' inputs), then
    every product and sum in float32. Its gradient is the chunked path's flash backward. q, k, v: (B, N, H, Dh)."""
    qh = _heads_first(q) * q.shape[-1] ** -0.5
    return _heads_first(_fused(qh, _heads_first(k), _heads_first(v), dtype))


def fused_applies(q, dtype) -> bool:
    """Whether `fused_attention` can run this call: float32 inputs, float32 or bf16 matmuls, a head_dim the
    kernel takes, and the kernel built here (otherwise the JAX attention runs)."""
    return (dtype in matmul.COMPUTE_DTYPES and q.dtype == jnp.float32 and q.shape[-1] % 16 == 0
            and q.shape[-1] <= 128 and attention_ffi.available())


def chunked_attention(q, k, v, *, chunk: int, precision=None, dtype=None):
    """Query-chunked attention, equal to `dense_attention` row by row. q, k, v: (B, N, H, Dh)."""
    qh = _heads_first(q) * q.shape[-1] ** -0.5
    return _heads_first(_chunked(qh, _heads_first(k), _heads_first(v), chunk, precision, dtype))


def multi_head_attention(q, k, v, *, return_probs: bool = False, chunk: int | None = None, precision=None,
                         dtype=None, impl: str = "jax"):
    """The attention every block uses: with impl="ffi" the C++ kernel where it applies (`fused_applies`), else
    chunked (memory-efficient, with the fast gradient) unless probabilities are asked for or `chunk` is None; a
    sequence of at most `chunk` tokens is a single block. See `dense_attention` for shapes."""
    if impl == "ffi" and not return_probs and fused_applies(q, dtype):
        return fused_attention(q, k, v, dtype), None
    if chunk and not return_probs:
        return chunked_attention(q, k, v, chunk=chunk, precision=precision, dtype=dtype), None
    return dense_attention(q, k, v, return_probs=return_probs, precision=precision, dtype=dtype)
