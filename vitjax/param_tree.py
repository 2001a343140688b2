"""Nested parameter dicts and their dotted names: {"blocks": {"0": {"norm1": {"scale": x}}}} <-> "blocks.0.norm1.scale".

Dotted names are the DINO/PyTorch state_dict's spelling; strict loaders compare flat {name: shape} dicts and
report the difference on one line.
"""

from __future__ import annotations

import jax
import numpy as np


def flatten(tree, prefix=""):
    """{"a": {"b": x}} -> {"a.b": x}."""
    flat = {}
    for k, v in tree.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(flatten(v, name + "."))
        else:
            flat[name] = v
    return flat


def unflatten(flat):
    """{"a.b": x} -> {"a": {"b": x}}."""
    tree = {}
    for name, v in flat.items():
        *parents, leaf = name.split(".")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return tree


def param_count(params) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))


def shapes(tree) -> dict[str, tuple[int, ...]]:
    """Flat {dotted name: shape} of a tree of arrays (or of jax.ShapeDtypeStruct leaves)."""
    return {k: tuple(np.shape(v)) for k, v in flatten(tree).items()}


def _listing(names, limit=6):
    names = sorted(names)
    shown = ", ".join(names[:limit])
    return shown + (f" (+{len(names) - limit} more)" if len(names) > limit else "")


def mismatch_report(found: dict, expected: dict) -> str | None:
    """One line naming missing, unexpected and mis-shaped keys of flat {name: shape} dicts; None if equal."""
    missing = expected.keys() - found.keys()
    unexpected = found.keys() - expected.keys()
    misshaped = [
        f"{k} {tuple(found[k])} (expected {tuple(expected[k])})"
        for k in sorted(found.keys() & expected.keys())
        if tuple(found[k]) != tuple(expected[k])
    ]
    parts = []
    if missing:
        parts.append(f"missing {len(missing)} keys: {_listing(missing)}")
    if unexpected:
        parts.append(f"unexpected {len(unexpected)} keys: {_listing(unexpected)}")
    if misshaped:
        parts.append(f"mis-shaped {len(misshaped)} keys: {_listing(misshaped, 4)}")
    return "; ".join(parts) or None
