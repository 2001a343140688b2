"""Patch-classification heads as a Flax module: (features) -> per-patch log-probabilities.

Two heads, with params named after the authors' PyTorch `nn.Sequential` layers (indices of the Linear layers
in the Sequential; ReLU and LogSoftmax have no params):

    mlp:    Sequential(Linear(384, 200), ReLU, Linear(200, 100), ReLU, Linear(100, C), LogSoftmax)
            -> {"0": {kernel (384, 200), bias (200,)}, "2": {kernel (200, 100), ...}, "4": {kernel (100, C), ...}}
    linear: Sequential(Linear(384, C), LogSoftmax) -> {"0": {kernel (384, C), bias (C,)}}

Kernels are (in, out), i.e. torch weights transposed. Initialisation is torch.nn.Linear's default:
weight and bias both U(-1/sqrt(fan_in), 1/sqrt(fan_in)). The matmuls follow the `Execution` (bf16 when the
backbone's are).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax

from vitjax import execution as execution_lib
from vitjax import param_tree
from vitjax.classes import CLASS_NAMES
from vitjax.execution import DEFAULT, Execution
from vitjax.layers import Dense, torch_uniform

KINDS = ("mlp", "linear")
MLP_HIDDEN = (200, 100)  # the authors' MLP head: 384-200-100-C


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """Architecture of a head. Frozen and hashable: a static argument to `jax.jit`."""

    kind: str = "mlp"
    num_classes: int = len(CLASS_NAMES)
    dim: int = 384
    hidden: tuple[int, ...] = MLP_HIDDEN  # the MLP's hidden widths (unused by the linear head)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"head kind must be one of {KINDS}, got {self.kind!r}")
        if self.num_classes < 2:
            raise ValueError(f"a head needs at least 2 classes, got {self.num_classes}")
        object.__setattr__(self, "hidden", tuple(self.hidden))  # lists from JSON -> hashable

    @classmethod
    def from_record(cls, fields: dict) -> "HeadConfig":
        """From a saved record, dropping the execution fields older records hold (`precision`)."""
        return cls(**{k: v for k, v in fields.items() if k not in execution_lib.FIELDS})

    @property
    def widths(self) -> tuple[int, ...]:
        """Layer widths from input to output: (384, 200, 100, C) or (384, C)."""
        inner = self.hidden if self.kind == "mlp" else ()
        return (self.dim, *inner, self.num_classes)

    @property
    def layer_names(self) -> tuple[str, ...]:
        """Sequential indices of the Linear layers: every Linear but the last is followed by a ReLU."""
        return tuple(str(2 * i) for i in range(len(self.widths) - 1))


class PatchHead(nn.Module):
    """features (..., 384) -> (..., C) log-softmax over the last axis."""

    config: HeadConfig
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, features):
        w, names = self.config.widths, self.config.layer_names
        x = features
        for i, name in enumerate(names):
            init = torch_uniform(w[i])
            x = Dense(w[i + 1], self.execution, kernel_init=init, bias_init=init, name=name)(x)
            if i < len(names) - 1:
                x = jax.nn.relu(x)
        return jax.nn.log_softmax(x, axis=-1)


def _example_features(config: HeadConfig):
    return jax.numpy.zeros((1, config.dim), jax.numpy.float32)


def init(key: jax.Array, config: HeadConfig) -> dict:
    """torch.nn.Linear's default init for every layer (`PatchHead.init`'s params)."""
    return PatchHead(config).init(key, _example_features(config))["params"]


def param_shapes(config: HeadConfig) -> dict:
    """Nested {layer: {kernel: shape, bias: shape}}, read off the module."""
    abstract = jax.eval_shape(lambda k: init(k, config), jax.random.key(0))
    return param_tree.unflatten(param_tree.shapes(abstract))


def apply(params: dict, features, config: HeadConfig, *, execution: Execution | None = None):
    """Per-patch log-probabilities. features (..., 384) -> (..., C), log-softmax over the last axis."""
    return PatchHead(config, execution_lib.resolve(execution)).apply({"params": params}, features)
