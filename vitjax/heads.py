"""Patch-classification heads: functions of (params, features) -> per-patch log-probabilities.

Two heads, with params named after the authors' PyTorch `nn.Sequential` layers (indices of the Linear layers
in the Sequential; ReLU and LogSoftmax have no params):

    mlp:    Sequential(Linear(384, 200), ReLU, Linear(200, 100), ReLU, Linear(100, C), LogSoftmax)
            -> {"0": {kernel (384, 200), bias (200,)}, "2": {kernel (200, 100), ...}, "4": {kernel (100, C), ...}}
    linear: Sequential(Linear(384, C), LogSoftmax) -> {"0": {kernel (384, C), bias (C,)}}

Kernels are (in, out), i.e. torch weights transposed. Initialisation is torch.nn.Linear's default:
weight and bias both U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

KINDS = ("mlp", "linear")


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """Frozen and hashable: a static argument to `jax.jit`."""

    kind: str = "mlp"
    num_classes: int = 7
    dim: int = 384
    hidden: tuple[int, ...] = (200, 100)  # the MLP's hidden widths (unused by the linear head)
    precision: str | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"head kind must be one of {KINDS}, got {self.kind!r}")
        if self.num_classes < 2:
            raise ValueError(f"a head needs at least 2 classes, got {self.num_classes}")
        object.__setattr__(self, "hidden", tuple(self.hidden))  # lists from JSON -> hashable

    @property
    def widths(self) -> tuple[int, ...]:
        """Layer widths from input to output: (384, 200, 100, C) or (384, C)."""
        inner = self.hidden if self.kind == "mlp" else ()
        return (self.dim, *inner, self.num_classes)

    @property
    def layer_names(self) -> tuple[str, ...]:
        """Sequential indices of the Linear layers: every Linear but the last is followed by a ReLU."""
        return tuple(str(2 * i) for i in range(len(self.widths) - 1))


def param_shapes(config: HeadConfig) -> dict:
    w = config.widths
    return {
        name: {"kernel": (w[i], w[i + 1]), "bias": (w[i + 1],)} for i, name in enumerate(config.layer_names)
    }


def init(key: jax.Array, config: HeadConfig) -> dict:
    """torch.nn.Linear's default init for every layer."""
    params = {}
    w = config.widths
    for i, (name, k) in enumerate(zip(config.layer_names, jax.random.split(key, len(config.layer_names)))):
        bound = 1.0 / math.sqrt(w[i])
        kw, kb = jax.random.split(k)
        params[name] = {
            "kernel": jax.random.uniform(kw, (w[i], w[i + 1]), jnp.float32, -bound, bound),
            "bias": jax.random.uniform(kb, (w[i + 1],), jnp.float32, -bound, bound),
        }
    return params


def apply(params: dict, features, config: HeadConfig):
    """Per-patch log-probabilities. features (..., 384) -> (..., C), log-softmax over the last axis."""
    x = features
    names = config.layer_names
    for i, name in enumerate(names):
        p = params[name]
        x = jnp.einsum("...i,io->...o", x, p["kernel"], precision=config.precision) + p["bias"]
        if i < len(names) - 1:
            x = jax.nn.relu(x)
    return jax.nn.log_softmax(x, axis=-1)
