"""bfloat16 matmul inputs with float32 accumulation: close to float32 on a fixed input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from convert import dino_names
from vitjax import vit
from vitjax.execution import Execution


def test_bf16_tokens_close_to_f32(reference):
    sd = {k: v.numpy() for k, v in reference.state_dict().items()}
    x = jnp.asarray(np.random.default_rng(0).standard_normal((1, 96, 128, 3)).astype(np.float32))
    f = jax.jit(lambda p, x, c, e: vit.apply(p, x, c, execution=e), static_argnums=(2, 3))
    for depth in (1, 3):
        c32 = vit.ViTConfig(depth=depth)
        p = dino_names.from_dino(sd, c32)
        a, b = f(p, x, c32, Execution()), f(p, x, c32, Execution(compute_dtype="bfloat16"))
        assert b.dtype == jnp.float32
        rel = float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a))
        assert 1e-5 < rel <= 1e-2, rel  # really reduced precision, and still within 1% (measured ~0.4%)
        assert float(jnp.abs(a - b).max()) <= 0.1


def test_unknown_compute_dtype():
    with pytest.raises(ValueError, match="compute_dtype must be one of"):
        Execution(compute_dtype="float16")


def test_kernels_cast_once_give_the_same_tokens():
    """nav.pilot stores the kernels in bf16 for a bf16 pilot: only kernels change dtype, and the tokens equal
    those of casting on every call (the cast is the same rounding, done once)."""
    c, bf16 = vit.ViTConfig(depth=1), Execution(compute_dtype="bfloat16")
    p = vit.init(jax.random.key(3), c)
    cast = vit.cast_kernels(p, "bfloat16")
    dtypes = {k: v.dtype for k, v in vit.flatten(cast).items()}
    assert {k for k, d in dtypes.items() if d == jnp.bfloat16} == {k for k in dtypes if k.endswith(".kernel")}
    assert dtypes["blocks.0.attn.qkv.bias"] == dtypes["pos_embed"] == jnp.float32
    x = jax.random.normal(jax.random.key(4), (1, 32, 40, 3))
    f = jax.jit(lambda p, x: vit.apply(p, x, c, execution=bf16))
    np.testing.assert_array_equal(np.asarray(f(cast, x)), np.asarray(f(p, x)))
