"""The settings of a DINO pretraining run: one dataclass; flags, defaults (main_dino.py's) and presets derive from it.

`--preset cpu` changes the defaults of the flags not given explicitly (a 3-block ViT-S/8 on small crops, a small
head, a few epochs: minutes on a laptop CPU). RUN/config.json is the dataclass as JSON; `--resume` reads it back
strictly (every field present with its type, nothing unknown: one line naming the problem otherwise), and compares
the settings that shape the results (all but the resumable frames, video_every, workers) with the copy config.json
keeps of them under "started_with", written with the run and left alone by an edit of the settings: a difference is
refused naming the field (--resume continues a run as it was started; a run from before the copy resumes as it
did). A config.json of another command (train.run's) is refused as such. The machinery
(flags, presets, the strict read, --resume's rules, the atomic write) is cli/settings.py's, shared with train.run's
settings; what is train.pretrain's own is here: the dataclass, the presets, the value rules (`check`) and the
fields added since runs were first written (`ADDED_FIELDS`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from cli import settings
from cli.settings import ConfigError, flag, record, setting as _s

RANGE = ("MIN", "MAX")  # the metavar of a (min, max) pair


@dataclasses.dataclass(frozen=True, kw_only=True)
class PretrainConfig:
    frames: str = _s(help="a folder of images and/or videos, or one video file", resumable=True)
    init: str = _s(help="random, or a backbone dir (python -m convert.dino_to_flax, or a pretraining's backbone/)")
    blocks: int | None = _s(None, help="ViT blocks: the depth of a random backbone (default 12), or keep the first "
                            "N of --init (default: all)")
    # DINO head and loss (main_dino.py)
    out_dim: int = _s(65536, help="DINO head output dimension")
    head_hidden: int = _s(2048, help="DINO head hidden width")
    bottleneck: int = _s(256, help="DINO head bottleneck width")
    norm_last_layer: bool = _s(True, help="weight-normalised last layer with weight_g fixed to 1")
    momentum_teacher: float = _s(0.996, help="teacher EMA momentum, cosine to 1")
    warmup_teacher_temp: float = _s(0.04, help="teacher temperature at the start of its warm-up")
    teacher_temp: float = _s(0.04, help="teacher temperature after its warm-up")
    warmup_teacher_temp_epochs: int = _s(0, help="epochs of the teacher temperature's linear warm-up")
    # optimisation
    epochs: int = _s(100, help="epochs (one pass over --epoch-size frames each)")
    batch_size: int = _s(64, help="total batch (images), split over the devices when divisible")
    lr: float = _s(0.0005, help="peak AdamW learning rate for a total batch of 256 (scaled linearly)")
    min_lr: float = _s(1e-6, help="learning rate at the end of the cosine")
    warmup_epochs: int = _s(10, help="epochs of the learning rate's linear warm-up")
    weight_decay: float = _s(0.04, help="weight decay at the start (cosine)")
    weight_decay_end: float = _s(0.4, help="weight decay at the end")
    clip_grad: float = _s(3.0, help="per-tensor gradient norm clip (0: off)")
    freeze_last_layer: int = _s(1, help="epochs during which the head's last layer is not trained")
    drop_path_rate: float = _s(0.1, help="the student's stochastic depth rate")
    # multi-crop
    global_size: int = _s(224, help="global crop size (px)")
    local_size: int = _s(96, help="local crop size (px)")
    local_crops_number: int = _s(8, help="local crops per image")
    global_crops_scale: tuple[float, float] = _s((0.4, 1.0), help="global crops' area range", metavar=RANGE)
    local_crops_scale: tuple[float, float] = _s((0.05, 0.4), help="local crops' area range", metavar=RANGE)
    # colour augmentation (DataAugmentationDINO's fixed values): a domain whose classes are colours (yellow and
    # white lane markings) may want less colour invariance than ImageNet
    p_jitter: float = _s(0.8, help="probability of colour jitter per view")
    brightness: float = _s(0.4, help="colour jitter brightness strength")
    contrast: float = _s(0.4, help="colour jitter contrast strength")
    saturation: float = _s(0.2, help="colour jitter saturation strength")
    hue: float = _s(0.1, help="colour jitter hue strength (turns, <= 0.5)")
    p_grayscale: float = _s(0.2, help="probability of grayscale per view")
    p_solarize: float = _s(0.2, help="probability of solarisation of the second global view")
    p_blur_first: float = _s(1.0, help="probability of Gaussian blur of the first global view")
    p_blur_second: float = _s(0.1, help="probability of Gaussian blur of the second global view")
    p_blur_local: float = _s(0.5, help="probability of Gaussian blur per local view")
    # iBOT's masked patch prediction (bytedance/ibot): the dense objective DINO's CLS loss lacks
    patch_loss_weight: float = _s(0.0, help="weight of iBOT's masked patch loss (iBOT: 1.0); 0: DINO alone")
    mask_prob: float = _s(0.5, help="share of global crops masked for the patch loss")
    mask_ratio: tuple[float, float] = _s((0.1, 0.5), help="masked share of a masked crop's patches", metavar=RANGE)
    # run
    epoch_size: int = _s(0, help="frames per epoch, drawn without replacement (0: all)")
    video_every: int = _s(10, help="keep every N-th frame of a video", resumable=True)
    bf16: bool = _s(False, help="bf16 matmuls (float32 accumulation)")
    seed: int = _s(0, help="init, data order, augmentations and drop path")
    workers: int = _s(4, help="host threads preparing crops", resumable=True)
    preset: str | None = record(None, help="defaults for the flags not given explicitly")


# fields added after runs were made: a config.json without one reads as the value those runs had (DINO alone, with
# DataAugmentationDINO's fixed blur probabilities)
ADDED_FIELDS = {"patch_loss_weight": 0.0, "mask_prob": 0.5, "mask_ratio": (0.1, 0.5), "p_blur_first": 1.0,
                "p_blur_second": 0.1, "p_blur_local": 0.5}
# cpu: a 3-block ViT-S/8 on 64 px global and 32 px local crops with a small head: ~1 s a step of 16 images on a
# 2-core CPU. Every field stays a flag: e.g. --epochs 30 for a longer run.
PRESETS = {"cpu": {"blocks": 3, "out_dim": 4096, "head_hidden": 512, "bottleneck": 128, "epochs": 10,
                   "batch_size": 16, "warmup_epochs": 1, "global_size": 64, "local_size": 32,
                   "local_crops_number": 4, "workers": 2},
           # dino-vits8: DINO's published ViT-S/8 settings (the dino_deitsmall8_300ep run of facebookresearch/dino:
           # 300 epochs, total batch 1024, out_dim 65536 without a normalised last layer, teacher temperature
           # 0.04 -> 0.07 over 30 epochs, 10 local crops, global crops' scale from 0.25, local ones' up to 0.25);
           # the rest are this dataclass's defaults, main_dino.py's (--lr is per 256 images, scaled linearly). It
           # needs a TPU pod slice or GPU hosts (README "Pretraining on a TPU pod or a GPU cluster").
           "dino-vits8": {"blocks": 12, "out_dim": 65536, "norm_last_layer": False, "teacher_temp": 0.07,
                          "warmup_teacher_temp_epochs": 30, "epochs": 300, "batch_size": 1024,
                          "local_crops_number": 10, "global_crops_scale": (0.25, 1.0),
                          "local_crops_scale": (0.05, 0.25)}}
STARTED_WITH = "started_with"  # config.json's copy of the result-shaping settings (trained_with), for --resume
SCHEMA = settings.Schema(PretrainConfig, prog="python -m train.pretrain", presets=PRESETS, added=ADDED_FIELDS,
                         info_keys=(STARTED_WITH,))  # checks the presets: a typo in one fails at import
FIELDS = SCHEMA.fields
REQUIRED = SCHEMA.required  # unless --resume
RESUMABLE = SCHEMA.resumable


def parser(doc: str) -> argparse.ArgumentParser:
    return SCHEMA.parser(doc)


def check(cfg: PretrainConfig) -> None:
    positive = ("out_dim", "head_hidden", "bottleneck", "epochs", "batch_size", "global_size", "local_size",
                "video_every", "workers")
    for name in positive:
        if getattr(cfg, name) < 1:
            raise ConfigError(f"{flag(name)} must be >= 1, got {getattr(cfg, name)}")
    for name in ("local_crops_number", "warmup_epochs", "warmup_teacher_temp_epochs", "freeze_last_layer",
                 "epoch_size", "clip_grad", "drop_path_rate", "lr", "min_lr"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{flag(name)} must be >= 0, got {getattr(cfg, name)}")
    if cfg.warmup_epochs > cfg.epochs or cfg.warmup_teacher_temp_epochs > cfg.epochs:
        raise ConfigError(f"the warm-ups ({cfg.warmup_epochs}, {cfg.warmup_teacher_temp_epochs} epochs) must fit in "
                          f"--epochs {cfg.epochs}")
    if cfg.patch_loss_weight < 0:
        raise ConfigError(f"--patch-loss-weight must be >= 0, got {cfg.patch_loss_weight}")
    for name in ("p_jitter", "p_grayscale", "p_solarize", "p_blur_first", "p_blur_second", "p_blur_local",
                 "mask_prob"):
        if not 0 <= getattr(cfg, name) <= 1:
            raise ConfigError(f"{flag(name)} must be in [0, 1], got {getattr(cfg, name)}")
    for name in ("brightness", "contrast", "saturation"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"--{name} must be >= 0, got {getattr(cfg, name)}")
    if not 0 <= cfg.hue <= 0.5:
        raise ConfigError(f"--hue must be in [0, 0.5], got {cfg.hue}")
    if not 0 <= cfg.drop_path_rate < 1:
        raise ConfigError(f"--drop-path-rate must be in [0, 1), got {cfg.drop_path_rate}")
    if cfg.blocks is not None and not 1 <= cfg.blocks <= 12:
        raise ConfigError(f"--blocks must be 1..12, got {cfg.blocks}")
    lo, hi = cfg.mask_ratio
    if not 0 < lo <= hi < 1:
        raise ConfigError(f"--mask-ratio must satisfy 0 < MIN <= MAX < 1, got {lo} {hi}")
    if min(cfg.teacher_temp, cfg.warmup_teacher_temp) <= 0:
        raise ConfigError("the teacher temperatures must be > 0")


def _check_saved(path: Path, cfg: PretrainConfig) -> None:
    """A config.json's settings: refused naming the file (its values are flags' values, named as the flags)."""
    try:
        check(cfg)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e} (edited?)") from None


def read(path) -> PretrainConfig:
    """RUN/config.json -> its settings, checked strictly (cli/settings.py) and by `check`; one line naming the
    problem otherwise."""
    values, _ = SCHEMA.read(path)
    cfg = PretrainConfig(**values)
    _check_saved(Path(path), cfg)
    return cfg


def _as_json(value):
    """A value as config.json holds it (tuples as lists)."""
    return list(value) if isinstance(value, tuple) else value


def trained_with(cfg: PretrainConfig) -> dict:
    """The settings that shape a run's results: all but those --resume may change (frames, video_every, workers).
    config.json keeps them twice: as the settings, and under "started_with", the copy an edit of the settings does
    not touch (train.run keeps its own in its "model" record)."""
    return {name: _as_json(getattr(cfg, name)) for name in SCHEMA.settings if name not in RESUMABLE}


def _same(a, b) -> bool:
    """JSON values equal as config.json spells them: 1 and 1.0 alike, but a bool is never a number."""
    if isinstance(a, list) or isinstance(b, list):
        return isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    return a == b


def check_unchanged(path, cfg: PretrainConfig, info: dict) -> None:
    """--resume continues a run as it was started: a result-shaping setting that differs from config.json's
    "started_with" copy is refused, named. A run from before the copy has none: nothing to compare."""
    if STARTED_WITH not in info:
        return
    recorded = info[STARTED_WITH]
    if not isinstance(recorded, dict):
        raise ConfigError(f"{path}: field {STARTED_WITH!r} is {recorded!r}, not an object (edited?)")
    recorded = {**{k: _as_json(v) for k, v in ADDED_FIELDS.items()}, **recorded}
    for name, value in trained_with(cfg).items():
        if name not in recorded:
            raise ConfigError(f"{path}: field '{STARTED_WITH}.{name}' is missing (edited?)")
        if not _same(value, recorded[name]):
            raise ConfigError(f"{path}: field {name!r} is {value!r}, but the run was started with "
                              f"{recorded[name]!r} (edited? --resume continues a run as it was started)")


def _refuse_foreign(path: Path) -> None:
    """--resume of a directory whose config.json is another command's (train.run's: no 'frames', fields of its
    own): one line saying so, before the strict read names the first field it does not know."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return  # unreadable, not UTF-8 or not JSON: the strict read says which
    if not isinstance(saved, dict) or "frames" in saved:
        return
    unknown = [k for k in saved if k not in FIELDS and k != STARTED_WITH]
    if not unknown:
        return  # ours with 'frames' deleted: the strict read names it missing
    named = ", ".join(map(repr, unknown[:3])) + (f" and {len(unknown) - 3} more" if len(unknown) > 3 else "")
    theirs = "; it is train.run's: resume it with python -m train.run" if {"data", "model"} <= set(saved) else ""
    raise ConfigError(f"--resume: {path} is not a train.pretrain run's config.json (no field 'frames'; fields "
                      f"{named}{theirs})")


def resolve(args: argparse.Namespace) -> PretrainConfig:
    """Flags -> config: config.json with --resume (only resumable flags may be given; the result-shaping settings
    as the run was started, check_unchanged), else flags > preset > defaults."""
    path = Path(args.out) / settings.CONFIG_FILE
    if args.resume:
        _refuse_foreign(path)
    cfg = SCHEMA.resolve(args, check_saved=_check_saved)
    if args.resume:
        check_unchanged(path, cfg, SCHEMA.read(path)[1])
    check(cfg)  # the flags given (on --resume: the resumable ones, over values config.json passed with)
    return cfg


def write(cfg: PretrainConfig, out: Path) -> None:
    """RUN/config.json: every field (tuples as lists) and the "started_with" copy of the result-shaping ones,
    written whole or not at all."""
    settings.write_json(Path(out) / settings.CONFIG_FILE, dataclasses.asdict(cfg) | {STARTED_WITH: trained_with(cfg)})
