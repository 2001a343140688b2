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


def test_chunked_gradients_equal_dense():
    keys = jax.random.split(jax.random.key(0), 3)
    q, k, v = (jax.random.normal(kk, (1, 50, 2, 8)) for kk in keys)
    loss_d = lambda q, k, v: jnp.sum(jnp.sin(attention.dense_attention(q, k, v, return_probs=False)[0]))
    loss_c = lambda q, k, v: jnp.sum(jnp.sin(attention.chunked_attention(q, k, v, chunk=16)))
    gd = jax.grad(loss_d, argnums=(0, 1, 2))(q, k, v)
    gc = jax.grad(loss_c, argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(gd, gc):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


def test_dispatch():
    q = k = v = jnp.ones((1, 10, 1, 4))
    assert attention.multi_head_attention(q, k, v, return_probs=True, chunk=4)[1].shape == (1, 1, 10, 10)
    out, probs = attention.multi_head_attention(q, k, v, chunk=4)
    assert probs is None and out.shape == (1, 10, 1, 4)
