"""Query-chunked attention equals dense attention, for chunk sizes that do and do not divide N."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vitjax import attention


def _float64_attention(q, k, v):
    q, k, v = (np.asarray(x, np.float64).transpose(0, 2, 1, 3) for x in (q, k, v))
    logits = q @ k.swapaxes(-1, -2) / np.sqrt(q.shape[-1])
    e = np.exp(logits - logits.max(-1, keepdims=True))
    return ((e / e.sum(-1, keepdims=True)) @ v).transpose(0, 2, 1, 3)


def _softmax_then_matmul(q, k, v):
    """DINO's formula in float32: (softmax(q k^T * scale)) v."""
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) * q.shape[-1] ** -0.5
    return jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits, axis=-1), v)


@pytest.mark.parametrize("n, chunk", [(65, 16), (65, 13), (901, 256), (100, 128), (64, 64), (3601, 256)])
def test_chunked_equals_dense(n, chunk):
    keys = jax.random.split(jax.random.key(n), 3)
    q, k, v = (jax.random.normal(kk, (1 if n > 1000 else 2, n, 6, 64)) for kk in keys)
    dense, _ = attention.dense_attention(q, k, v, return_probs=False)
    chunked = jax.jit(attention.chunked_attention, static_argnames="chunk")(q, k, v, chunk=chunk)
    assert chunked.shape == dense.shape
    assert float(jnp.abs(chunked - dense).max()) <= 1e-5
    assert float(jnp.abs(chunked - _softmax_then_matmul(q, k, v)).max()) <= 1e-5


@pytest.mark.parametrize("n, chunk", [(65, 13), (901, 256)])
def test_chunked_is_as_exact_as_softmax_then_matmul_on_peaked_attention(n, chunk):
    """With 2x larger q and k (logits up to ~30, rows nearly one-hot) float32 itself is ~1e-5 off: normalising
    after the matmul must be about as close to float64 as DINO's softmax-then-matmul in float32 is. Measured over
    6 seeds: mean error 1.10-1.13x, max error 0.93-1.38x DINO's (at q, k scale 1: 1.22-1.30x mean, all < 1e-6),
    the price of dividing once per output instead of once per probability."""
    keys = jax.random.split(jax.random.key(n), 3)
    q, k, v = (2.0 * jax.random.normal(kk, (2, n, 6, 64)) for kk in keys)
    exact = _float64_attention(q, k, v)
    chunked = jax.jit(attention.chunked_attention, static_argnames="chunk")(q, k, v, chunk=chunk)
    dense, _ = attention.dense_attention(q, k, v, return_probs=False)
    ref = np.abs(np.asarray(_softmax_then_matmul(q, k, v)) - exact)
    for ours in (chunked, dense):
        err = np.abs(np.asarray(ours) - exact)
        assert err.mean() <= 1.5 * ref.mean(), (err.mean(), ref.mean())
        assert err.max() <= 2.0 * ref.max(), (err.max(), ref.max())  # and no outlier (max errors are one-off)


@pytest.mark.parametrize("n, chunk", [(50, 16), (65, 13), (37, 64), (901, 256)])
def test_chunked_gradients_equal_dense(n, chunk):
    """The hand-written flash backward (padded last block included) equals autodiff through dense attention."""
    keys = jax.random.split(jax.random.key(n), 4)
    q, k, v = (jax.random.normal(kk, (2, n, 3, 16)) for kk in keys[:3])
    w = jax.random.normal(keys[3], q.shape)
    loss_d = lambda q, k, v: jnp.sum(jnp.sin(attention.dense_attention(q, k, v, return_probs=False)[0]) * w)
    loss_c = lambda q, k, v: jnp.sum(jnp.sin(attention.chunked_attention(q, k, v, chunk=chunk)) * w)
    gd = jax.grad(loss_d, argnums=(0, 1, 2))(q, k, v)
    gc = jax.jit(jax.grad(loss_c, argnums=(0, 1, 2)))(q, k, v)
    for a, b in zip(gd, gc):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-5)


@pytest.mark.parametrize("n, chunk, expected", [(3601, 256, (15, 241)), (901, 256, (4, 226)), (100, 128, (1, 100)),
                                                (14401, 256, (57, 253)), (64, 64, (1, 64))])
def test_balanced_blocks(n, chunk, expected):
    n_blocks, size = attention.balanced_blocks(n, chunk)
    assert (n_blocks, size) == expected
    assert size <= chunk and n_blocks * size >= n > (n_blocks - 1) * size


def test_dispatch():
    q = k = v = jnp.ones((1, 10, 1, 4))
    assert attention.multi_head_attention(q, k, v, return_probs=True, chunk=4)[1].shape == (1, 1, 10, 10)
    out, probs = attention.multi_head_attention(q, k, v, chunk=4)
    assert probs is None and out.shape == (1, 10, 1, 4)
