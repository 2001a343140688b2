"""Query-chunked attention equals dense attention, for chunk sizes that do and do not divide N."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vitjax import attention


@pytest.mark.parametrize("n, chunk", [(65, 16), (65, 13), (901, 256), (100, 128), (64, 64)])
def test_chunked_equals_dense(n, chunk):
    keys = jax.random.split(jax.random.key(n), 3)
    q, k, v = (2.0 * jax.random.normal(kk, (2, n, 6, 64)) for kk in keys)
    dense, _ = attention.dense_attention(q, k, v, return_probs=False)
    chunked = jax.jit(attention.chunked_attention, static_argnames="chunk")(q, k, v, chunk=chunk)
    assert chunked.shape == dense.shape
    assert float(jnp.abs(chunked - dense).max()) <= 1e-5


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
