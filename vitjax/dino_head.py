"""DINO's projection head as a Flax linen module, with DINO's parameter names (`vision_transformer.DINOHead`).

    x (..., in_dim) -> Linear(in_dim, 2048) -> GELU -> Linear(2048, 2048) -> GELU -> Linear(2048, 256)
      -> L2-normalise -> weight-normalised Linear(256, out_dim, no bias) -> (..., out_dim)

Parameters (DINO's state_dict `head.*` names; kernels are (in, out) = torch weight transposed, the weight-normed
last layer keeps torch's own layout because its names are torch's):

    mlp.0.{kernel (in_dim, 2048), bias}   mlp.2.{kernel (2048, 2048), bias}   mlp.4.{kernel (2048, 256), bias}
    last_layer.weight_g (out_dim, 1)      last_layer.weight_v (out_dim, 256)

The last layer's weight is `weight_v * (weight_g / ||weight_v||)` with the norm over each output row
(torch.nn.utils.weight_norm, dim=0). DINO fills weight_g with 1, and with `norm_last_layer` never trains it
(requires_grad False): here its gradient is stopped and the DINO train step gives it no update, so it stays 1.
Initialisation: the MLP's Linear weights trunc_normal(std 0.02), biases 0 (DINOHead._init_weights); weight_v is
torch's default Linear init U(-1/sqrt(256), 1/sqrt(256)) (weight_norm is applied after _init_weights).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from vitjax import execution as execution_lib
from vitjax import matmul, param_tree
from vitjax.execution import DEFAULT, Execution
from vitjax.layers import Dense, gelu, torch_uniform

NORMALIZE_EPS = 1e-12  # torch.nn.functional.normalize's default eps (the norm is clamped to it)


@dataclasses.dataclass(frozen=True)
class DINOHeadConfig:
    """Architecture of the head; DINO's defaults (main_dino.py: out_dim 65536, norm_last_layer True). Frozen and
    hashable: a static argument to `jax.jit`."""

    in_dim: int = 384
    out_dim: int = 65536
    hidden_dim: int = 2048
    bottleneck_dim: int = 256
    nlayers: int = 3
    norm_last_layer: bool = True

    def __post_init__(self):
        if self.nlayers < 2:  # DINO's nlayers=1 (one bare Linear) is not offered: main_dino always uses 3
            raise ValueError(f"nlayers must be >= 2, got {self.nlayers}")
        for name in ("in_dim", "out_dim", "hidden_dim", "bottleneck_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def mlp_names(self) -> tuple[str, ...]:
        """Sequential indices of the MLP's Linear layers (a GELU sits between two): "0", "2", "4" for 3 layers."""
        return tuple(str(2 * i) for i in range(self.nlayers))


class WeightNormLinear(nn.Module):
    """torch.nn.utils.weight_norm(nn.Linear(in, out, bias=False)): x (..., in) -> (..., out)."""

    features: int
    frozen_g: bool
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        g = self.param("weight_g", nn.initializers.ones, (self.features, 1))  # (out, 1)
        v = self.param("weight_v", torch_uniform(d), (self.features, d))  # (out, in), torch's layout
        if self.frozen_g:
            g = jax.lax.stop_gradient(g)
        norm = jnp.sqrt(jnp.sum(v * v, axis=1, keepdims=True))  # (out, 1): ||v|| per output row
        w = v * (g / norm)  # torch._weight_norm's order
        ex = self.execution
        return matmul.einsum("...i,oi->...o", x, w, precision=ex.precision, dtype=ex.compute_dtype)


class MLP(nn.Module):
    """The head's `mlp` Sequential: Linear layers named by their index, exact GELU between them."""

    config: DINOHeadConfig
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        c = self.config
        widths = (c.hidden_dim,) * (c.nlayers - 1) + (c.bottleneck_dim,)
        for i, (name, width) in enumerate(zip(c.mlp_names, widths)):
            if i:
                x = gelu(x)  # nn.GELU: exact erf
            x = Dense(width, self.execution, name=name)(x)
        return x


class DINOHead(nn.Module):
    """(..., in_dim) features (the CLS token) -> (..., out_dim) logits (before DINO's temperatures)."""

    config: DINOHeadConfig
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        c = self.config
        x = MLP(c, self.execution, name="mlp")(x)
        norm = jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True))
        x = x / jnp.maximum(norm, NORMALIZE_EPS)  # F.normalize(x, dim=-1, p=2)
        return WeightNormLinear(c.out_dim, c.norm_last_layer, self.execution, name="last_layer")(x)


def _example(config: DINOHeadConfig):
    return jnp.zeros((1, config.in_dim), jnp.float32)


def init(key: jax.Array, config: DINOHeadConfig) -> dict:
    return DINOHead(config).init(key, _example(config))["params"]


def param_shapes(config: DINOHeadConfig) -> dict:
    abstract = jax.eval_shape(lambda k: init(k, config), jax.random.key(0))
    return param_tree.unflatten(param_tree.shapes(abstract))


def apply(params: dict, x, config: DINOHeadConfig, *, execution: Execution | None = None):
    return DINOHead(config, execution_lib.resolve(execution)).apply({"params": params}, x)
