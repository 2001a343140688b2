"""Stochastic depth (DINO's `drop_path`): what `vit.VisionTransformer(..., drop_path_rate=r)` applies in training.

DINO builds its student with `drop_path_rate=0.1` (main_dino.py) and the teacher without; block i of `depth`
drops its residual branches with probability `linspace(0, rate, depth)[i]` (the "stochastic depth decay rule"),
per sample: `x + mask * branch / keep` with mask ~ Bernoulli(keep = 1 - p). DINO's Block calls its DropPath on
the attention branch and again on the MLP branch, so the two branches draw their masks apart.

The rate is a module field of the ViT, not part of its config: the DINO student is
`vit.VisionTransformer(config, execution, drop_path_rate=0.1)`, with the same parameter tree as the teacher and
every loader of backbones. The masks come from the "drop_path" rng stream:
`model.apply({"params": p}, images, rngs={"drop_path": key})`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

RNG = "drop_path"  # the rng stream name the masks are drawn from


def drop_path(x, rate: float, key):
    """DINO's drop_path in training: x (B, ...) with whole samples zeroed with probability `rate`, the others
    scaled by 1 / (1 - rate). rate 0: x itself (no draw)."""
    if rate == 0.0:
        return x
    keep = 1.0 - rate
    shape = (x.shape[0],) + (1,) * (x.ndim - 1)  # one draw per sample
    mask = jnp.floor(keep + jax.random.uniform(key, shape, x.dtype))  # 1 with probability keep, like torch
    return x / keep * mask


def block_rates(drop_path_rate: float, depth: int) -> tuple[float, ...]:
    """The per-block rates of DINO's decay rule: linspace(0, rate, depth) in float32 (torch.linspace's dtype)."""
    return tuple(float(r) for r in np.linspace(0.0, drop_path_rate, depth, dtype=np.float32))
