"""The Flax layers the ViT and the heads are built from, with PyTorch's arithmetic and DINO's names.

`Dense` and `LayerNorm` are written out rather than taken from `flax.linen` so that every matmul goes through
`vitjax.matmul.einsum` (float32 or bf16 inputs with f32 accumulation, chosen by the `Execution`) and the
normalisation is exactly torch.nn.LayerNorm's (biased variance of the centred values), which keeps the model
bit-for-bit what it was as pure functions. Parameter names are Flax's (`kernel` (in, out), `bias`, `scale`).

Initialisers (key, shape, dtype) -> array, as PyTorch/DINO initialise:
    trunc_normal_002   DINO's trunc_normal_(std=0.02, a=-2, b=2) (absolute bounds: +-100 std)
    torch_uniform(n)   U(-1/sqrt(n), 1/sqrt(n)): torch's default for Linear and Conv2d weights and biases
"""

from __future__ import annotations

import math
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from vitjax import matmul
from vitjax.execution import DEFAULT, Execution

Initializer = Callable[..., jax.Array]


def gelu(x):
    """Exact (erf) GELU the way torch.nn.GELU computes it: x * 0.5 * (1 + erf(x / sqrt(2))). jax.nn.gelu's exact
    form goes through erfc, which XLA:CPU evaluates several times more slowly; the two agree with torch alike."""
    return x * 0.5 * (1.0 + jax.lax.erf(x * jnp.asarray(math.sqrt(0.5), x.dtype)))


def trunc_normal_002(key, shape, dtype=jnp.float32):
    return 0.02 * jax.random.truncated_normal(key, -2.0 / 0.02, 2.0 / 0.02, shape, dtype)


def torch_uniform(fan_in: int) -> Initializer:
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Dense(nn.Module):
    """x @ kernel + bias over the last axis: (..., in) -> (..., features); kernel (in, out) = torch weight.T."""

    features: int
    execution: Execution = DEFAULT
    kernel_init: Initializer = trunc_normal_002
    bias_init: Initializer = nn.initializers.zeros

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        ex = self.execution
        return matmul.einsum("...i,io->...o", x, kernel, precision=ex.precision, dtype=ex.compute_dtype) + bias


class LayerNorm(nn.Module):
    """torch.nn.LayerNorm over the last axis (biased variance), weight called `scale`."""

    eps: float = 1e-6

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (d,))
        bias = self.param("bias", nn.initializers.zeros, (d,))
        mean = jnp.mean(x, axis=-1, keepdims=True)
        xc = x - mean
        var = jnp.mean(xc * xc, axis=-1, keepdims=True)
        return xc * jax.lax.rsqrt(var + self.eps) * scale + bias
