"""The one einsum every matmul of the model goes through: float32, or bfloat16 inputs with float32 results.

On CPUs with AVX512-BF16/AMX (and on GPU/TPU) a bf16 x bf16 -> f32 matmul runs on the matrix units, while bf16
outputs would lose accuracy for nothing (the sums are float32 anyway); the benchmark in results/bench.json
measures the whole pipeline both ways. Everything that is not a matmul (LayerNorm, softmax, GELU, residuals)
stays float32.
"""

from __future__ import annotations

import jax.numpy as jnp

COMPUTE_DTYPES = (None, "bfloat16")


def einsum(spec: str, a, b, *, precision=None, dtype: str | None = None):
    if dtype is None:
        return jnp.einsum(spec, a, b, precision=precision)
    return jnp.einsum(spec, a.astype(dtype), b.astype(dtype), precision=precision,
                      preferred_element_type=jnp.float32)
