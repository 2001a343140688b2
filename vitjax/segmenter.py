"""The trained segmentation model: backbone + head as one function of (params, images), and its bundle on disk.

    params = {"backbone": <vit params>, "head": <heads params>}
    log_probs(params, images, config) -> (B, H/8, W/8, C) per-patch log-probabilities
    predict(params, images, config)   -> (B, H/8, W/8) int32 class ids

`images` are (B, H, W, 3) RGB with H, W multiples of 8: uint8 (normalised here with the ImageNet mean/std) or
float32 already normalised. A trained run exports its best model to RUN/model/:

    RUN/model/params/     orbax (v1) checkpoint of the params dict above
    RUN/model/model.json  {"format": "vitjax.segmenter", "format_version": 1, "vit": {...}, "head": {...},
                           "class_names": [...], "resolution": R, "source": {...}}

    import vitjax
    model = vitjax.load("runs/cpu")          # a run directory (or its model/ directory)
    labels = model.predict(frames_uint8)      # (B, R/8, R/8), jitted
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vitjax import backbone_store, heads, json_record, preprocess, vit
from vitjax.atomic_dir import atomic_directory

FORMAT = "vitjax.segmenter"
FORMAT_VERSION = 1


class ModelFormatError(ValueError):
    """A model directory that cannot be loaded; the message is one line."""


@dataclasses.dataclass(frozen=True)
class SegmenterConfig:
    vit: vit.ViTConfig
    head: heads.HeadConfig


def log_probs(params, images, config: SegmenterConfig, *, pos_embed=None):
    """(B, H, W, 3) uint8 or normalised float -> (B, H/8, W/8, C) log-probabilities. `pos_embed`: see vit.apply."""
    if images.dtype == jnp.uint8:
        images = preprocess.normalize_uint8(images)
    feats = vit.patch_features(params["backbone"], images, config.vit, pos_embed=pos_embed)  # (B, H/8, W/8, 384)
    return heads.apply(params["head"], feats, config.head)


def predict(params, images, config: SegmenterConfig, *, pos_embed=None):
    """(B, H, W, 3) -> (B, H/8, W/8) int32 class ids."""
    return jnp.argmax(log_probs(params, images, config, pos_embed=pos_embed), axis=-1).astype(jnp.int32)


@dataclasses.dataclass
class Segmenter:
    """A loaded model: everything needed to run it."""

    params: dict
    config: SegmenterConfig
    class_names: tuple[str, ...]
    resolution: int  # the training resolution (the model runs at any multiple of 8)
    source: dict

    def predict(self, images):
        return _predict_jit(self.params, jnp.asarray(images), self.config)

    def log_probs(self, images):
        return _log_probs_jit(self.params, jnp.asarray(images), self.config)


_predict_jit = jax.jit(predict, static_argnums=2)
_log_probs_jit = jax.jit(log_probs, static_argnums=2)


def _config_json(config: SegmenterConfig) -> dict:
    return {"vit": dataclasses.asdict(config.vit), "head": dataclasses.asdict(config.head)}


def save(out_dir, params, config: SegmenterConfig, class_names, resolution: int, source: dict) -> Path:
    """Write RUN/model-style directory `out_dir` atomically (temporary sibling, then rename)."""
    import orbax.checkpoint as ocp

    host = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, **_config_json(config)}
    meta |= {"class_names": list(class_names), "resolution": resolution, "source": source}
    with atomic_directory(out_dir, overwrite=True) as tmp:
        ocp.v1.save(tmp / "params", host)
        (tmp / "model.json").write_text(json.dumps(meta, indent=2) + "\n")
    return Path(out_dir).absolute()


def _read_meta(model_dir: Path) -> dict:
    missing = f"{model_dir} holds no trained model (no model.json; has training finished?)"
    return json_record.read(model_dir / "model.json", FORMAT, FORMAT_VERSION, ModelFormatError, missing)


def load(run_dir) -> Segmenter:
    """The model exported by `python -m train.run` to RUN/model (pass RUN or RUN/model). Needs no torch."""
    import orbax.checkpoint as ocp

    run_dir = Path(run_dir)
    model_dir = run_dir / "model" if (run_dir / "model").is_dir() else run_dir
    meta = _read_meta(model_dir)
    try:
        config = SegmenterConfig(vit.ViTConfig(**meta["vit"]), heads.HeadConfig(**meta["head"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFormatError(f"{model_dir / 'model.json'} has an invalid config: {e}") from None
    expected = vit.flatten({"backbone": vit.param_shapes(config.vit), "head": heads.param_shapes(config.head)})
    try:
        params = ocp.v1.load((model_dir / "params").absolute())  # numpy leaves; checked below, then put on the device
    except Exception as e:  # orbax raises many types for a damaged checkpoint
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelFormatError(f"cannot read {model_dir / 'params'}: {first}") from None
    found = {k: np.shape(v) for k, v in vit.flatten(params).items()} if isinstance(params, dict) else {}
    report = backbone_store.mismatch_report(found, expected)
    if report:
        raise ModelFormatError(f"{model_dir / 'params'} does not match model.json: {report}")
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    return Segmenter(params, config, tuple(meta["class_names"]), int(meta["resolution"]), meta.get("source", {}))
