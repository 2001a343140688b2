"""A converted backbone on disk: an orbax checkpoint of the params and a `meta.json` beside it.

    DIR/params/     orbax (v1) pytree checkpoint of the nested param dict (float32 numpy arrays)
    DIR/meta.json   {"format": "vitjax.backbone", "format_version": 1, "config": {...}, "depth": n,
                     "param_count": ..., "source": {"file": ..., "sha256": ..., ...}}

Loading is strict: every expected key with its exact shape, nothing extra; a mismatch names the keys.
Writing is atomic: everything goes to a temporary sibling directory that is renamed into place, so an
existing DIR is either left untouched or replaced whole.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from vitjax import json_record, vit
from vitjax.atomic_dir import atomic_directory

FORMAT = "vitjax.backbone"
FORMAT_VERSION = 1


class BackboneFormatError(ValueError):
    """A backbone directory or param tree that does not match the architecture. The message is one line."""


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


def check_params(params: dict, config: vit.ViTConfig) -> None:
    """Raise BackboneFormatError unless `params` has exactly the keys and shapes of `config`."""
    found = {k: np.shape(v) for k, v in vit.flatten(params).items()}
    expected = vit.flatten(vit.param_shapes(config))
    report = mismatch_report(found, expected)
    if report:
        raise BackboneFormatError(f"params do not match ViT-S/8 depth {config.depth}: {report}")


def save(out_dir, params: dict, config: vit.ViTConfig, source: dict, *, overwrite: bool = False) -> Path:
    """Write `params` and meta.json to `out_dir` atomically; returns the directory."""
    import orbax.checkpoint as ocp

    check_params(params, config)
    host = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": dataclasses.asdict(config),
        "depth": config.depth,
        "param_count": vit.param_count(host),
        "source": source,
    }
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        ocp.v1.save(tmp / "params", host)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return Path(out_dir).absolute()


def read_meta(path) -> dict:
    missing = f"{path} is not a vitjax backbone directory: meta.json is missing"
    return json_record.read(Path(path) / "meta.json", FORMAT, FORMAT_VERSION, BackboneFormatError, missing)


def config_from_meta(meta: dict) -> vit.ViTConfig:
    fields = {f.name for f in dataclasses.fields(vit.ViTConfig)}
    cfg = meta.get("config")
    if not isinstance(cfg, dict) or cfg.keys() - fields:
        extra = sorted(cfg.keys() - fields) if isinstance(cfg, dict) else cfg
        raise BackboneFormatError(f"meta.json config has unknown fields: {extra}")
    try:
        return vit.ViTConfig(**cfg)
    except (TypeError, ValueError) as e:
        raise BackboneFormatError(f"meta.json config is invalid: {e}") from None


def load(path) -> tuple[dict, vit.ViTConfig]:
    """(params as jax arrays, config) from a directory written by `save`."""
    import orbax.checkpoint as ocp

    path = Path(path)
    config = config_from_meta(read_meta(path))
    if not (path / "params").is_dir():
        raise BackboneFormatError(f"{path} has no params/ checkpoint")
    try:
        params = ocp.v1.load((path / "params").absolute())  # orbax wants absolute paths
    except Exception as e:  # orbax raises many types for a damaged checkpoint; report it on one line
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise BackboneFormatError(f"cannot read {path / 'params'}: {first}") from None
    check_params(params, config)
    return jax.tree.map(lambda x: jax.numpy.asarray(x, jax.numpy.float32), params), config
