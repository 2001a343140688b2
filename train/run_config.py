"""The settings of a training run: one dataclass from which the CLI flags, the paper defaults and the presets derive.

Each `RunConfig` field is spelled once, with its default (the paper's recipe; its learning rates are train/steps.py's
`LR`, the optimisers' own) and its help text; `parser()` builds the flags from the fields, `PAPER` reads the
defaults off them, and `PRESETS` only lists overrides, checked against the fields at import. `--preset cpu` changes
only the defaults of flags not given explicitly. RUN/config.json is `dataclasses.asdict(RunConfig)` plus a record
of the model and versions; `--resume` reads it back strictly (`read`: valid JSON, every field present with its type
and an allowed value, nothing unknown; each problem is one line naming the field). Its "out" is where the run was
created, kept for the record and for older code that reads the file: a resumed run lives where --out points now
(the directory may have been moved or copied since).

The machinery (flags, presets, the strict read, --resume's rules, the atomic write) is cli/settings.py's, shared
with train.pretrain's settings; train.run's own is here: the value rules (`check`), the fields added since runs
were first written (`ADDED_FIELDS`), the model record --resume compares, and --blocks' rule for a CNN backbone.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from cli import settings
from cli.settings import ConfigError, flag, record as _record, setting as _setting
from train import steps
from vitjax import backbones
from vitjax.resnet import ARCHS as CNN_ARCHS
from vitjax.resolution import resolution_error

ARCHS = ("vit", *CNN_ARCHS)
# Fields added after runs were first written: a config.json without one reads as this value (what those runs had).
ADDED_FIELDS = {"arch": None, "compute_dtype": None}
INFO_KEYS = ("model", "versions")  # written to config.json for the record, not settings


# kw_only: settings without a default (data, init) may sit among those with one, in config.json's key order.
@dataclasses.dataclass(frozen=True, kw_only=True)
class RunConfig:
    data: str = _setting(help="VOC-layout dataset directory", resumable=True)
    out: str = _record(help="run directory (in config.json: where it was created)")
    init: str = _setting(help="backbone dir (python -m convert.dino_to_flax), a run dir, or random")
    arch: str | None = _setting(None, choices=ARCHS, help="the backbone of --init random (default vit); with a "
                                "backbone or run dir, a check of what it holds")
    blocks: int | None = _setting(None, help="keep the first N ViT blocks (default: all); a CNN cut is used whole")
    phase: str = _setting("both", choices=("head", "finetune", "both"),
                          help="both: head, then finetune from the best head checkpoint")
    head: str = _setting("mlp", choices=("mlp", "linear"), help="mlp: D-200-100-C; linear: D-C (D: 384 ViT, 512 CNN)")
    epochs_head: int = _setting(200, help="epochs of the head phase, backbone frozen")
    epochs_finetune: int = _setting(200, help="epochs of the finetune phase, everything trainable")
    epoch_size: int = _setting(1000, help="images per epoch, drawn with replacement")
    batch_size: int = _setting(1, help="split over the devices when divisible")
    resolution: int = _setting(480, help="square training input, a multiple of 8")
    lr_head: float = _setting(steps.LR["head"], help="Adam learning rate of the head phase")
    lr_finetune: float = _setting(steps.LR["finetune"], help="AdamW (weight decay 0.01) learning rate of the "
                                  "finetune phase")
    compute_dtype: str | None = _setting(None, choices=("bfloat16",),
                                         help="matmul inputs of the train steps (default float32); master weights, "
                                              "optimiser and accumulation stay float32, validation runs in float32")
    seed: int = _setting(0, help="init, data order and augmentations")
    workers: int = _setting(4, help="host threads preparing batches", resumable=True)
    preset: str | None = _record(None, help="defaults for the flags not given explicitly")

    @property
    def phases(self) -> tuple[str, ...]:
        return ("head", "finetune") if self.phase == "both" else (self.phase,)

    def epochs(self, phase: str) -> int:
        return self.epochs_head if phase == "head" else self.epochs_finetune

    def to_json(self) -> dict:
        """config.json's settings; a field added later is left out at its old value, so the file keeps the layout
        runs from before it have (`read` fills it back in)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in ADDED_FIELDS or v != ADDED_FIELDS[k]}


# cpu: trains on the bundled simulator dataset in a few minutes on a small CPU, 3 blocks at 128x128 (256 patches).
# sim: the closed-loop driver, ViT-1 at 240x240 (900 patches) on a made simulator set (train.make_dataset sim
# --n 3000), the paper's head and both phases, 15,000 steps: about 30 minutes on a 2-core CPU (head steps ~35 ms,
# finetune ~130 ms, plus a validation pass per epoch).
PRESETS = {
    "cpu": {"resolution": 128, "blocks": 3, "epochs_head": 5, "epochs_finetune": 2, "epoch_size": 200},
    "sim": {"resolution": 240, "blocks": 1, "epochs_head": 5, "epochs_finetune": 10, "epoch_size": 1000},
}
SCHEMA = settings.Schema(RunConfig, prog="python -m train.run", presets=PRESETS, added=ADDED_FIELDS,
                         info_keys=INFO_KEYS)  # checks the presets: a typo in one fails at import
FIELDS = SCHEMA.fields
SETTINGS = SCHEMA.settings
REQUIRED = SCHEMA.required  # unless --resume
PAPER = SCHEMA.defaults
RESUMABLE = SCHEMA.resumable  # the rest: from config.json
check_preset = SCHEMA.check_preset


def flag_type(name: str) -> type:
    """The field's annotation without its `| None`: what argparse converts the flag's text to."""
    return SCHEMA.flag_type(name)


def add_passthrough(parser: argparse.ArgumentParser, names) -> None:
    """train.run's flags `names` on another command's parser (default None: not given, train.run decides)."""
    SCHEMA.add_flags(parser, names, help=lambda name: f"train.run's: {FIELDS[name].metadata['help']}")


def parser(doc: str) -> argparse.ArgumentParser:
    return SCHEMA.parser(doc)


def check_model_record(path, record) -> None:
    """The "model" record of config.json that train.run's --resume compares with the dataset (its class names) and
    with the model the settings give (architecture, init): present and of the right shape, or refused naming it."""
    if not isinstance(record, dict):
        raise ConfigError(f"{path}: field 'model' is missing or not an object (edited?)")
    names = record.get("class_names")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"{path}: field 'model.class_names' is {names!r}, not a list of class names (edited?)")
    families = [k for k in backbones.RECORD_KEYS.values() if k in record]
    if len(families) != 1 or not isinstance(record[families[0]], dict):
        raise ConfigError(f"{path}: field 'model' must hold one backbone record of "
                          f"{sorted(backbones.RECORD_KEYS.values())}, found {families} (edited?)")
    for key, kind in (("head", dict), ("init", str)):
        if not isinstance(record.get(key), kind):
            raise ConfigError(f"{path}: field 'model.{key}' is {record.get(key)!r}, not {kind.__name__} (edited?)")


def trained_with(cfg: RunConfig) -> dict:
    """The settings that shape a run's results: all but those --resume may change (data, workers). train.run keeps
    them in config.json's "model" record too ("settings"), the copy an edit of the settings does not touch."""
    return {name: getattr(cfg, name) for name in SETTINGS if name not in RESUMABLE}


def check_unchanged(path, cfg: RunConfig, record: dict) -> None:
    """--resume continues a run as it was started: a setting that differs from the record is refused, named."""
    recorded = record.get("settings")
    if recorded is None:
        return  # a run from before the record: only its model (architecture, classes) can be compared
    if not isinstance(recorded, dict):
        raise ConfigError(f"{path}: field 'model.settings' is {recorded!r}, not an object (edited?)")
    recorded = {**ADDED_FIELDS, **recorded}
    for name, value in trained_with(cfg).items():
        if name not in recorded or recorded[name] != value:
            raise ConfigError(f"{path}: field {name!r} is {value!r}, but the run was started with "
                              f"{recorded.get(name)!r} (edited? --resume continues a run as it was started)")


def read(path) -> tuple[dict, dict]:
    """RUN/config.json -> (settings by field name, the info record {"model", "versions"}), checked strictly.

    Refused, naming the field: unreadable, not JSON (e.g. truncated), not an object, an unknown or a missing field,
    a value of the wrong type, not finite or outside its choices (cli/settings.py). The info record is checked by
    its user (check_model_record)."""
    return SCHEMA.read(path)


def check(cfg: RunConfig, spell=flag) -> None:
    """The values a run needs; `spell(name)` names a setting in the message (a flag, or a config.json field)."""
    for name in ("epochs_head", "epochs_finetune"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{spell(name)} must be >= 0")
    if any(cfg.epochs(p) == 0 for p in cfg.phases):
        raise ConfigError(f"{spell('phase')} {cfg.phase} needs at least one epoch per phase")
    if cfg.epoch_size < cfg.batch_size or cfg.batch_size < 1:
        raise ConfigError(f"{spell('epoch_size')} {cfg.epoch_size} must be >= {spell('batch_size')} {cfg.batch_size} "
                          ">= 1")
    if cfg.blocks is not None and not 1 <= cfg.blocks <= 12:
        raise ConfigError(f"{spell('blocks')} must be 1..12, got {cfg.blocks}")


def _check_saved(path: Path, cfg: RunConfig) -> None:
    """A resumed run's settings as config.json holds them: refused naming the file and the field."""
    try:
        check(cfg, spell=lambda name: f"field {name!r}")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e} (edited?)") from None
    message = resolution_error(cfg.resolution, f"{path}: field 'resolution'")
    if message:
        raise ConfigError(message)


def resolve(args: argparse.Namespace) -> RunConfig:
    """Flags -> RunConfig: from config.json with --resume, else explicit flags > preset > paper defaults.

    A resumed run's `out` is --out as given, not config.json's "out" (where the run was created)."""
    cfg = SCHEMA.resolve(args, check_saved=_check_saved, out=str(Path(args.out)))
    if args.resume:
        return cfg
    arch = cfg.arch if cfg.init == "random" else backbones.arch_in(cfg.init)
    if arch in CNN_ARCHS:  # a ResNet cut has a fixed depth: a preset's --blocks does not apply to it
        if args.blocks is not None:
            raise ConfigError(f"--blocks keeps ViT blocks; the {arch} backbone is used whole (drop --blocks)")
        cfg = dataclasses.replace(cfg, blocks=None)
    check(cfg)
    return cfg


def random_backbone(cfg: RunConfig) -> backbones.Config:
    """The backbone config of --init random: --arch (default the ViT) with --blocks blocks for the ViT."""
    return backbones.config_for(cfg.arch or "vit", cfg.blocks)


def write(cfg: RunConfig, info: dict) -> None:
    """RUN/config.json: the settings, plus `info` ({"model": ..., "versions": ...}) for the record; written whole
    or not at all (a full disk leaves no half file)."""
    settings.write_json(Path(cfg.out) / settings.CONFIG_FILE, cfg.to_json() | info)
