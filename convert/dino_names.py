"""DINO state_dict names <-> vitjax param names: a rename and a transpose, nothing else.

The table below is the whole conversion. Every vitjax name comes from `vitjax.vit.param_shapes`; the DINO
name and layout follow from the suffix rule that matches it. timm's `vit_small_patch8_224.dino` uses the same
names as DINO.
"""

from __future__ import annotations

import numpy as np

from vitjax import vit

# (vitjax suffix, DINO suffix, axes that take a DINO array to the vitjax layout). First match wins.
NAME_TABLE = (
    ("patch_embed.proj.kernel", "patch_embed.proj.weight", (2, 3, 1, 0)),  # (384,3,8,8) OIHW -> (8,8,3,384) HWIO
    (".kernel", ".weight", (1, 0)),  # torch Linear (out, in) -> (in, out)
    (".scale", ".weight", None),  # LayerNorm weight
    (".bias", ".bias", None),
    ("cls_token", "cls_token", None),
    ("pos_embed", "pos_embed", None),
)


def _rule(ours: str):
    for our_suffix, dino_suffix, axes in NAME_TABLE:
        if ours.endswith(our_suffix):
            return ours[: len(ours) - len(our_suffix)] + dino_suffix, axes
    raise KeyError(f"no conversion rule for {ours}")


def dino_shapes(config: vit.ViTConfig) -> dict[str, tuple[int, ...]]:
    """{DINO state_dict name: shape} of a backbone with `config.depth` blocks."""
    out = {}
    for ours, shape in vit.flatten(vit.param_shapes(config)).items():
        name, axes = _rule(ours)
        out[name] = tuple(shape[i] for i in np.argsort(axes)) if axes else tuple(shape)
    return out


def from_dino(state_dict: dict[str, np.ndarray], config: vit.ViTConfig) -> dict:
    """Nested vitjax params from a DINO-named flat dict that holds (at least) every key of `config`."""
    flat = {}
    for ours, shape in vit.flatten(vit.param_shapes(config)).items():
        name, axes = _rule(ours)
        value = np.asarray(state_dict[name], np.float32)
        value = np.ascontiguousarray(value.transpose(axes)) if axes else value
        assert value.shape == tuple(shape), (ours, value.shape, shape)
        flat[ours] = value
    return vit.unflatten(flat)


def to_dino(params: dict) -> dict[str, np.ndarray]:
    """The inverse of `from_dino`: a flat DINO-named dict of float32 numpy arrays."""
    out = {}
    for ours, value in vit.flatten(params).items():
        name, axes = _rule(ours)
        value = np.asarray(value, np.float32)
        out[name] = np.ascontiguousarray(value.transpose(np.argsort(axes))) if axes else value
    return out
