"""The trained segmentation model: backbone + head as one Flax module, its functional form, and its bundle on disk.

    params = {"backbone": <backbone params>, "head": <heads params>}      ViT backbone (vitjax/vit.py)
    params = {"backbone": ..., "batch_stats": ..., "head": ...}           ResNet cut (vitjax/resnet.py)
    PatchSegmenter(config, execution).apply(variables(params), images) -> (B, H/8, W/8, C) log-probabilities
    log_probs(params, images, config)  the same, as a function
    predict(params, images, config)    -> (B, H/8, W/8) int32 class ids

`images` are (B, H, W, 3) RGB with H, W multiples of 8 (cnn32: of 16): uint8 (normalised here with the ImageNet
mean/std) or float32 already normalised. The backbone is either family (vitjax/backbones.py); the head sees
(B, H/8, W/8, D) features from both. A trained run exports its best model to RUN/model/ (vitjax/store.py):

    RUN/model/params/     orbax (v1) checkpoint of the params dict above
    RUN/model/model.json  {"format": "vitjax.segmenter", "format_version": 1, "vit": {...} or "resnet": {...},
                           "head": {...}, "class_names": [...], "resolution": R, "source": {...}}

    import vitjax
    model = vitjax.load("runs/cpu")                              # a run directory (or its model/ directory)
    labels = model.predict(frames_uint8)                          # (B, R/8, R/8), jitted
    fast = vitjax.load("runs/cpu", compute_dtype="bfloat16")      # the same model, bf16 matmuls
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp

from vitjax import execution as execution_lib
from vitjax import backbones, heads, param_tree, preprocess, store
from vitjax.execution import DEFAULT, Execution


@dataclasses.dataclass(frozen=True)
class SegmenterConfig:
    """Architecture of the whole model (what model.json records)."""

    backbone: backbones.Config  # vit.ViTConfig or resnet.ResNetConfig
    head: heads.HeadConfig

    def __post_init__(self):
        if backbones.feature_dim(self.backbone) != self.head.dim:
            raise ValueError(f"head input {self.head.dim} != {backbones.name(self.backbone)} features "
                             f"{backbones.feature_dim(self.backbone)}")


class PatchSegmenter(nn.Module):
    """(B, H, W, 3) uint8 or normalised float -> (B, H/8, W/8, C) log-probabilities. `pos_embed`: see vit."""

    config: SegmenterConfig
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, images, *, pos_embed=None):
        if images.dtype == jnp.uint8:
            images = preprocess.normalize_uint8(images)
        feats = backbones.features(self.config.backbone, self.execution, images, pos_embed=pos_embed)  # (B, h, w, D)
        return heads.PatchHead(self.config.head, self.execution, name="head")(feats)


def init(key: jax.Array, config: SegmenterConfig) -> dict:
    """{"backbone": DINO's init (ViT) or torch's (ResNet, + "batch_stats"), "head": torch.nn.Linear's} with
    independent keys."""
    return {**backbones.init(jax.random.fold_in(key, 0), config.backbone),
            "head": heads.init(jax.random.fold_in(key, 1), config.head)}


def param_shapes(config: SegmenterConfig) -> dict:
    return {**backbones.shapes(config.backbone), "head": heads.param_shapes(config.head)}


def variables(params) -> dict:
    """The Flax variables of `PatchSegmenter` from a param tree: {"params": {"backbone", "head"}} and, for a
    ResNet, {"batch_stats": {"backbone": ...}}."""
    out = {"params": {"backbone": params["backbone"], "head": params["head"]}}
    if backbones.STATS in params:
        out[backbones.STATS] = {"backbone": params[backbones.STATS]}
    return out


def log_probs(params, images, config: SegmenterConfig, *, execution: Execution | None = None, pos_embed=None):
    """(B, H, W, 3) uint8 or normalised float -> (B, H/8, W/8, C) log-probabilities."""
    model = PatchSegmenter(config, execution_lib.resolve(execution))
    return model.apply(variables(params), images, pos_embed=pos_embed)


def predict(params, images, config: SegmenterConfig, *, execution: Execution | None = None, pos_embed=None):
    """(B, H, W, 3) -> (B, H/8, W/8) int32 class ids."""
    lp = log_probs(params, images, config, execution=execution, pos_embed=pos_embed)
    return jnp.argmax(lp, axis=-1).astype(jnp.int32)


@dataclasses.dataclass
class Segmenter:
    """A loaded model: everything needed to run it. `execution` is how it runs (not saved with it)."""

    params: dict
    config: SegmenterConfig
    class_names: tuple[str, ...]
    resolution: int  # the training resolution (the model runs at any multiple of 8)
    source: dict
    execution: Execution = DEFAULT

    def predict(self, images):
        return _predict_jit(self.params, jnp.asarray(images), self.config, self.execution)

    def log_probs(self, images):
        return _log_probs_jit(self.params, jnp.asarray(images), self.config, self.execution)

    def with_execution(self, execution: Execution | None = None, **changes) -> "Segmenter":
        """The same model run another way: `model.with_execution(compute_dtype="bfloat16")`."""
        ex = execution_lib.resolve(execution if execution is not None else self.execution).replace(**changes)
        return dataclasses.replace(self, execution=ex)


_predict_jit = jax.jit(lambda p, x, c, e: predict(p, x, c, execution=e), static_argnums=(2, 3))
_log_probs_jit = jax.jit(lambda p, x, c, e: log_probs(p, x, c, execution=e), static_argnums=(2, 3))


def save(out_dir, params, config: SegmenterConfig, class_names, resolution: int, source: dict) -> Path:
    """Write a RUN/model-style directory `out_dir` atomically, replacing an existing one whole."""
    store.check_shapes(params, param_tree.flatten(param_shapes(config)), "params do not match the model config")
    record = {**backbones.to_record(config.backbone), "head": dataclasses.asdict(config.head),
              "class_names": list(class_names), "resolution": resolution, "source": source}
    return store.save(out_dir, params, store.SEGMENTER, record, overwrite=True)


def load(run_dir, *, execution: Execution | None = None, **execution_fields) -> Segmenter:
    """The model exported by `python -m train.run` to RUN/model (pass RUN or RUN/model). Needs no torch.

    How it runs: `execution=Execution(...)` or its fields directly, e.g. `load(run, compute_dtype="bfloat16")`."""
    run_dir = Path(run_dir)
    model_dir = run_dir / "model" if (run_dir / "model").is_dir() else run_dir
    meta = store.read_record(model_dir, store.SEGMENTER)
    try:
        config = SegmenterConfig(backbones.from_record(meta), heads.HeadConfig.from_record(meta["head"]))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise store.CheckpointFormatError(f"{model_dir / 'model.json'} has an invalid config: {e}") from None
    class_names, resolution = _names_and_resolution(model_dir / "model.json", meta, config)
    params = store.load_params(model_dir, store.SEGMENTER, param_tree.flatten(param_shapes(config)))
    ex = execution_lib.resolve(execution).replace(**execution_fields)
    return Segmenter(params, config, class_names, resolution, meta.get("source", {}), ex)


def _names_and_resolution(path: Path, meta: dict, config: SegmenterConfig) -> tuple[tuple[str, ...], int]:
    """model.json's class names (one per head output) and training resolution, or CheckpointFormatError (one line
    naming the file and the field): a head with more outputs than names would drive on classes nobody named."""
    names = meta.get("class_names")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise store.CheckpointFormatError(f"{path}: field 'class_names' is missing or not a list of names (edited?)")
    if len(names) != config.head.num_classes:
        raise store.CheckpointFormatError(f"{path}: {len(names)} class names for a head of "
                                          f"{config.head.num_classes} classes (edited?)")
    resolution = meta.get("resolution")
    if not isinstance(resolution, int) or isinstance(resolution, bool) or resolution < 1:
        raise store.CheckpointFormatError(f"{path}: field 'resolution' is {resolution!r}, not a positive int "
                                          "(edited?)")
    return tuple(names), resolution
