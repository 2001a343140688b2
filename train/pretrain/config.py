"""The settings of a DINO pretraining run: one dataclass; flags, defaults (main_dino.py's) and presets derive from it.

`--preset cpu` changes the defaults of the flags not given explicitly (a 3-block ViT-S/8 on small crops, a small
head, a few epochs: minutes on a laptop CPU). RUN/config.json is the dataclass as JSON; `--resume` reads it back
strictly (every field present with its type, nothing unknown: one line naming the problem otherwise).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import typing
from pathlib import Path


class ConfigError(ValueError):
    """A bad flag value or config.json; the message is one line."""


def _s(default=dataclasses.MISSING, help: str = "", resumable: bool = False):
    return dataclasses.field(default=default, metadata={"help": help, "resumable": resumable})


@dataclasses.dataclass(frozen=True, kw_only=True)
class PretrainConfig:
    frames: str = _s(help="a folder of images and/or videos, or one video file", resumable=True)
    init: str = _s(help="random, or a backbone dir (python -m convert.dino_to_flax, or a pretraining's backbone/)")
    blocks: int | None = _s(None, help="ViT blocks: the depth of a random backbone, or keep the first N of --init")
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
    global_crops_scale: tuple[float, float] = _s((0.4, 1.0), help="global crops' area range")
    local_crops_scale: tuple[float, float] = _s((0.05, 0.4), help="local crops' area range")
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
    mask_ratio: tuple[float, float] = _s((0.1, 0.5), help="masked share of a masked crop's patches")
    # run
    epoch_size: int = _s(0, help="frames per epoch, drawn without replacement (0: all)")
    video_every: int = _s(10, help="keep every N-th frame of a video", resumable=True)
    bf16: bool = _s(False, help="bf16 matmuls (float32 accumulation)")
    seed: int = _s(0, help="init, data order, augmentations and drop path")
    workers: int = _s(4, help="host threads preparing crops", resumable=True)
    preset: str | None = _s(None, help="defaults for the flags not given explicitly")


FIELDS = {f.name: f for f in dataclasses.fields(PretrainConfig)}
REQUIRED = tuple(n for n, f in FIELDS.items() if f.default is dataclasses.MISSING)
# fields added after runs were made: a config.json without them resumes with their defaults (the old behaviour)
ADDED_FIELDS = ("patch_loss_weight", "mask_prob", "mask_ratio", "p_blur_first", "p_blur_second", "p_blur_local")
RESUMABLE = tuple(n for n, f in FIELDS.items() if f.metadata["resumable"])
# cpu: a 3-block ViT-S/8 on 64 px global and 32 px local crops with a small head: ~1 s a step of 16 images on a
# 2-core CPU. Every field stays a flag: e.g. --epochs 30 for a longer run.
PRESETS = {"cpu": {"blocks": 3, "out_dim": 4096, "head_hidden": 512, "bottleneck": 128, "epochs": 10,
                   "batch_size": 16, "warmup_epochs": 1, "global_size": 64, "local_size": 32,
                   "local_crops_number": 4, "workers": 2}}


def _hint(name):
    return typing.get_type_hints(PretrainConfig)[name]


def _base(hint):
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args and typing.get_origin(hint) is not tuple else hint


for _name, _values in PRESETS.items():  # a typo in a preset fails at import
    assert set(_values) <= set(FIELDS) - set(REQUIRED), _name


def _bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {text!r}")


def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.pretrain", description=doc.split("\n")[0])
    for name, f in FIELDS.items():
        if name == "preset":
            continue
        flag, hint = "--" + name.replace("_", "-"), _hint(name)
        default = "required unless --resume" if f.default is dataclasses.MISSING else f"default: {f.default}"
        kw = {"default": None, "help": f"{f.metadata['help']} ({default})"}
        if typing.get_origin(hint) is tuple:
            p.add_argument(flag, type=float, nargs=2, metavar=("MIN", "MAX"), **kw)
        elif _base(hint) is bool:
            p.add_argument(flag, type=_bool, metavar="true|false", **kw)
        else:
            p.add_argument(flag, type=_base(hint), **kw)
    p.add_argument("--preset", choices=sorted(PRESETS), default=None, help=FIELDS["preset"].metadata["help"])
    p.add_argument("--out", required=True, type=str, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument("--kill-at-step", type=int, default=None, help=argparse.SUPPRESS)  # tests: SIGKILL itself
    return p


def check(cfg: PretrainConfig) -> None:
    positive = ("out_dim", "head_hidden", "bottleneck", "epochs", "batch_size", "global_size", "local_size",
                "video_every", "workers")
    for name in positive:
        if getattr(cfg, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    for name in ("local_crops_number", "warmup_epochs", "warmup_teacher_temp_epochs", "freeze_last_layer",
                 "epoch_size", "clip_grad", "drop_path_rate", "lr", "min_lr"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(cfg, name)}")
    if cfg.warmup_epochs > cfg.epochs or cfg.warmup_teacher_temp_epochs > cfg.epochs:
        raise ConfigError(f"the warm-ups ({cfg.warmup_epochs}, {cfg.warmup_teacher_temp_epochs} epochs) must fit in "
                          f"--epochs {cfg.epochs}")
    if cfg.patch_loss_weight < 0:
        raise ConfigError(f"--patch-loss-weight must be >= 0, got {cfg.patch_loss_weight}")
    for name in ("p_jitter", "p_grayscale", "p_solarize", "p_blur_first", "p_blur_second", "p_blur_local",
                 "mask_prob"):
        if not 0 <= getattr(cfg, name) <= 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(cfg, name)}")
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


def _typed(path, name, value):
    hint = _hint(name)
    if typing.get_origin(hint) is tuple:
        ok = isinstance(value, list) and len(value) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                                 for v in value)
        return tuple(float(v) for v in value) if ok else _bad(path, name, value)
    kinds = [k for k in (typing.get_args(hint) or (hint,))]
    for k in kinds:
        if k is type(None) and value is None:
            return None
        if k is bool and isinstance(value, bool):
            return value
        if k in (int, str) and isinstance(value, k) and not isinstance(value, bool):
            return value
        if k is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    return _bad(path, name, value)


def _bad(path, name, value):
    raise ConfigError(f"{path}: field {name!r} is {value!r}, not {_hint(name)} (edited?)")


def read(path) -> PretrainConfig:
    path = Path(path)
    try:
        saved = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"cannot read {path}: {getattr(e, 'strerror', None) or e}") from None
    if not isinstance(saved, dict):
        raise ConfigError(f"{path} is not a JSON object of settings (edited?)")
    unknown = sorted(set(saved) - set(FIELDS))
    missing = [n for n in FIELDS if n not in saved and n not in ADDED_FIELDS]
    if unknown or missing:
        raise ConfigError(f"{path}: " + (f"unknown field {unknown[0]!r}" if unknown else
                                         f"field {missing[0]!r} is missing") + " (edited?)")
    cfg = PretrainConfig(**{n: _typed(path, n, saved[n]) for n in FIELDS if n in saved})
    try:
        check(cfg)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e} (edited?)") from None
    return cfg


def resolve(args: argparse.Namespace) -> PretrainConfig:
    """Flags -> config: config.json with --resume (only resumable flags may be given), else flags > preset > defaults."""
    given = {k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(args).items()
             if k in FIELDS and v is not None}
    path = Path(args.out) / "config.json"
    if args.resume:
        extra = sorted(set(given) - set(RESUMABLE))
        if extra:
            raise ConfigError(f"--resume takes its settings from {path}; do not pass "
                              f"{', '.join('--' + e.replace('_', '-') for e in extra)}")
        return dataclasses.replace(read(path), **given)
    missing = [n for n in REQUIRED if n not in given]
    if missing:
        raise ConfigError(f"{' and '.join('--' + n for n in missing)} required (or --resume with an existing --out)")
    cfg = PretrainConfig(**PRESETS.get(given.get("preset"), {}) | given)
    check(cfg)
    return cfg


def write(cfg: PretrainConfig, out: Path) -> None:
    tmp = out / ".config.json.tmp"
    try:
        tmp.write_text(json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
        os.replace(tmp, out / "config.json")
    finally:
        tmp.unlink(missing_ok=True)
