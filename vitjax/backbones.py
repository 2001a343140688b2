"""The two backbone families behind one interface: DINO's ViT-S/8 (vitjax/vit.py) and the ResNet-50 cuts of the
paper's Table I (vitjax/resnet.py). Everything that builds, saves, loads or names a backbone asks here, so the
segmenter, training and the robot loop do not branch on the family themselves.

A segmenter's param tree (vitjax/segmenter.py) holds the backbone's entries beside the head's:

    ViT:     {"backbone": <vit params>, "head": ...}
    ResNet:  {"backbone": <resnet params>, "batch_stats": <its BatchNorm running statistics>, "head": ...}

"batch_stats" is Flax's collection of the ResNet's running means and variances. It travels in the same tree
(saved, loaded, cast and placed with the rest) but is never trained: the train steps freeze it and stop its
gradient, so BatchNorm always normalises with the statistics the backbone came with (train/steps.py says why).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax

from vitjax import param_tree, resnet, resolution, store, vit

Config = vit.ViTConfig | resnet.ResNetConfig
STATS = "batch_stats"  # the segmenter-tree key (and Flax collection) of BatchNorm running statistics
# model.json / config.json key of each family's architecture record (the ViT's predates the CNNs).
RECORD_KEYS = {vit.ViTConfig: "vit", resnet.ResNetConfig: "resnet"}
# The input side of every backbone must be a multiple of this: the ViT's patch; cnn32 halves twice more inside
# (layer3 at stride 16) before its transposed convolution brings it back to stride 8.
GRANULARITY = {"cnn24": 8, "cnn32": 16}


def record_key(config: Config) -> str:
    try:
        return RECORD_KEYS[type(config)]
    except KeyError:
        raise TypeError(f"not a backbone config: {config!r}") from None


def is_vit(config: Config) -> bool:
    return isinstance(config, vit.ViTConfig)


def arch(config: Config) -> str:
    """"vit", "cnn24" or "cnn32": train.run's --arch and convert.dino_to_flax's."""
    return "vit" if is_vit(config) else config.arch


def config_for(arch_name: str, depth: int | None = None) -> Config:
    """A backbone config by --arch: the ViT with `depth` blocks (default 12), or a ResNet cut (fixed depth)."""
    if arch_name == "vit":
        return vit.ViTConfig(depth=depth or 12)
    return resnet.ResNetConfig(arch_name)


def arch_in(directory) -> str | None:
    """The --arch a backbone or run directory holds, read off its record; None when there is no readable record
    (loading it later says what is wrong)."""
    directory = Path(directory)
    for fmt, where in ((store.BACKBONE, directory), (store.SEGMENTER, directory / "model"),
                       (store.SEGMENTER, directory)):
        try:
            record = store.read_record(where, fmt)
            if fmt is store.BACKBONE:  # a converted backbone: "family" (absent before the CNNs: a ViT)
                return resnet.ResNetConfig(**record["config"]).arch if record.get("family") == "resnet" else "vit"
            return arch(from_record(record))
        except store.CheckpointFormatError:
            continue
        except (KeyError, TypeError, ValueError):
            return None
    return None


def name(config: Config) -> str:
    """What tables and logs call it: "vit-3", "cnn24", "cnn32"."""
    return f"vit-{config.depth}" if is_vit(config) else config.arch


def feature_dim(config: Config) -> int:
    return config.dim


def stride(config: Config) -> int:
    """Pixels per class-map cell: 8 for every backbone here (the ViT's patch, the CNN cuts' output stride)."""
    return config.patch_size if is_vit(config) else resolution.PATCH


def granularity(config: Config) -> int:
    """An input side must be a positive multiple of this."""
    return config.patch_size if is_vit(config) else GRANULARITY[config.arch]


def features(config: Config, execution, images, *, pos_embed=None, train: bool = False):
    """Inside a parent's `nn.compact` method: (B, H, W, 3) normalised images -> (B, H/8, W/8, D) features, from
    a submodule named "backbone". `pos_embed` (ViT only): the embedding already resized to the grid."""
    if is_vit(config):
        tokens = vit.VisionTransformer(config, execution, name="backbone")(images, pos_embed=pos_embed)
        return vit.tokens_to_grid(tokens, images.shape, config)  # (B, H/8, W/8, 384)
    return resnet.ResNetBackbone(config, execution, train, name="backbone")(images)  # (B, H/8, W/8, 512)


def entries(variables_or_params, config: Config) -> dict:
    """A backbone's arrays as segmenter-tree entries: {"backbone"} for a ViT, {"backbone", "batch_stats"} for a
    ResNet (whose loaders and init give Flax variables {"params", "batch_stats"})."""
    if is_vit(config):
        return {"backbone": variables_or_params}
    return {"backbone": variables_or_params["params"], STATS: variables_or_params["batch_stats"]}


def init(key: jax.Array, config: Config) -> dict:
    """Random segmenter-tree entries: DINO's ViT initialisation, or torch's default for the ResNet (BatchNorm
    statistics mean 0, var 1)."""
    return entries(vit.init(key, config) if is_vit(config) else resnet.init(key, config), config)


def shapes(config: Config) -> dict:
    """The nested shapes of `entries` for `config`."""
    if is_vit(config):
        return {"backbone": vit.param_shapes(config)}
    return entries(resnet.variable_shapes(config), config)


def truncate(entries: dict, config: Config, blocks: int | None, error: type[Exception] = ValueError,
             name: str = "the backbone") -> tuple[dict, Config]:
    """A ViT's first `blocks` blocks (the final norm kept); a ResNet cut has a fixed depth and stays whole.
    More blocks than the ViT has raises `error` (the caller's own type), the message naming `name`."""
    if not is_vit(config) or blocks is None or blocks == config.depth:
        return entries, config
    if blocks > config.depth:
        raise error(f"--blocks {blocks}: {name} has only {config.depth} blocks")
    params = entries["backbone"]
    params = dict(params, blocks={str(i): params["blocks"][str(i)] for i in range(blocks)})
    return {"backbone": params}, dataclasses.replace(config, depth=blocks)


def param_count(tree: dict) -> int:
    """Trainable backbone parameters of a segmenter tree (running statistics are not parameters)."""
    return param_tree.param_count(tree["backbone"])


def load(path) -> tuple[dict, Config]:
    """(segmenter-tree entries, config) of a backbone directory written by `convert.dino_to_flax` (either
    family: its meta.json says which)."""
    record = store.read_record(path, store.BACKBONE)
    if record.get("family", "vit") == "resnet":
        variables, config = resnet.load(path)
    else:
        variables, config = vit.load(path)
    return entries(variables, config), config


def to_record(config: Config) -> dict:
    """{"vit": {...}} or {"resnet": {...}}: the architecture as model.json and config.json hold it."""
    return {record_key(config): dataclasses.asdict(config)}


def from_record(record: dict) -> Config:
    """The config of a record holding exactly one family key; KeyError / TypeError / ValueError otherwise."""
    found = [k for k in RECORD_KEYS.values() if k in record]
    if len(found) != 1:
        raise KeyError(f"expected one backbone record of {sorted(RECORD_KEYS.values())}, found {found}")
    if found[0] == "vit":
        return vit.ViTConfig.from_record(record["vit"])
    fields = record["resnet"]
    if not isinstance(fields, dict):
        raise TypeError(f"the resnet record must be a dict, got {fields!r}")
    return resnet.ResNetConfig(**fields)


def pos_embed_for(tree: dict, grid: tuple[int, int], config: Config):
    """The ViT's position embedding resized once to a (gh, gw) grid; None for a CNN (it has none)."""
    return vit.pos_embed_for(tree["backbone"], grid, config) if is_vit(config) else None
