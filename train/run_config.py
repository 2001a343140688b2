"""The settings of a training run: one dataclass from which the CLI flags, the paper defaults and the presets derive.

Each `RunConfig` field is spelled once, with its default (the paper's recipe) and its help text; `parser()` builds
the flags from the fields, `PAPER` reads the defaults off them, and `PRESETS` only lists overrides, checked
against the fields at import. `--preset cpu` changes only the defaults of flags not given explicitly. RUN/config.json
is `dataclasses.asdict(RunConfig)` plus a record of the model and versions; `--resume` reads it back strictly
(`read`: valid JSON, every field present with its type and an allowed value, nothing unknown; each problem is one
line naming the field). Its "out" is where the run was created, kept for the record and for older code that reads
the file: a resumed run lives where --out points now (the directory may have been moved or copied since).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import types
import typing
from pathlib import Path

from vitjax import backbones
from vitjax.resnet import ARCHS as CNN_ARCHS
from vitjax.resolution import resolution_error

_MISSING = dataclasses.MISSING
ARCHS = ("vit", *CNN_ARCHS)
# Fields added after runs were first written: a config.json without one reads as this value (what those runs had).
ADDED_FIELDS = {"arch": None, "compute_dtype": None}


def _setting(default=_MISSING, *, help: str, choices: tuple | None = None, resumable: bool = False):
    """A training setting: it gets a --flag. No default = required unless --resume (the paper fixes no value).

    resumable: --resume may change it (where the data lives, host threads), as neither alters the results.
    """
    return dataclasses.field(default=default, metadata={"setting": True, "help": help, "choices": choices,
                                                        "resumable": resumable})


def _record(default=_MISSING, *, help: str):
    """Kept in config.json but no setting: its flag is written by hand in parser() (it is not a training knob)."""
    return dataclasses.field(default=default, metadata={"setting": False, "help": help})


class ConfigError(ValueError):
    """A bad combination of flags; the message is one line."""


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
    lr_head: float = _setting(1e-3, help="Adam learning rate of the head phase")
    lr_finetune: float = _setting(1e-4, help="AdamW (weight decay 0.01) learning rate of the finetune phase")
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


FIELDS = {f.name: f for f in dataclasses.fields(RunConfig)}
SETTINGS = tuple(name for name, f in FIELDS.items() if f.metadata["setting"])
REQUIRED = tuple(name for name in SETTINGS if FIELDS[name].default is _MISSING)  # unless --resume
PAPER = types.MappingProxyType({name: FIELDS[name].default for name in SETTINGS if name not in REQUIRED})
RESUMABLE = tuple(name for name in SETTINGS if FIELDS[name].metadata["resumable"])  # the rest: from config.json
INFO_KEYS = ("model", "versions")  # written to config.json for the record, not settings


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def flag_type(name: str) -> type:
    """The field's annotation without its `| None`: what argparse converts the flag's text to."""
    hint = typing.get_type_hints(RunConfig)[name]
    return next(t for t in typing.get_args(hint) if t is not type(None)) if typing.get_args(hint) else hint


def add_passthrough(parser: argparse.ArgumentParser, names) -> None:
    """train.run's flags `names` on another command's parser (default None: not given, train.run decides)."""
    for name in names:
        field = FIELDS[name]
        parser.add_argument(flag(name), type=flag_type(name), choices=field.metadata["choices"], default=None,
                            help=f"train.run's: {field.metadata['help']}")


def check_preset(name: str, overrides: dict) -> None:
    """A preset may change only settings that have a paper default, with values of the field's type."""
    for key, value in overrides.items():
        if key not in PAPER:
            raise ConfigError(f"preset {name!r}: {key!r} is not a setting with a default (one of {', '.join(PAPER)})")
        kind = flag_type(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ConfigError(f"preset {name!r}: {key} = {value!r} is not {kind.__name__}")
        choices = FIELDS[key].metadata["choices"]
        if choices and value not in choices:
            raise ConfigError(f"preset {name!r}: {key} = {value!r} is not one of {choices}")


# cpu: trains on the bundled simulator dataset in a few minutes on a small CPU, 3 blocks at 128x128 (256 patches).
# sim: the closed-loop driver, ViT-1 at 240x240 (900 patches) on a made simulator set (train.make_dataset sim
# --n 3000), the paper's head and both phases, 15,000 steps: about 30 minutes on a 2-core CPU (head steps ~35 ms,
# finetune ~130 ms, plus a validation pass per epoch).
PRESETS = {
    "cpu": {"resolution": 128, "blocks": 3, "epochs_head": 5, "epochs_finetune": 2, "epoch_size": 200},
    "sim": {"resolution": 240, "blocks": 1, "epochs_head": 5, "epochs_finetune": 10, "epoch_size": 1000},
}
for _name, _overrides in PRESETS.items():
    check_preset(_name, _overrides)  # a typo in a preset fails at import, not silently at train time


def _help(name: str) -> str:
    f = FIELDS[name]
    if f.default is _MISSING:
        return f"{f.metadata['help']} (required unless --resume)"
    if f.default is None:  # the help text says what None means (e.g. blocks: all)
        return f.metadata["help"]
    return f"{f.metadata['help']} (default: {f.default})"


def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.run", description=doc.split("\n")[0])
    for name in SETTINGS:
        # default None: resolve() tells a flag given explicitly from one left to the preset or the paper
        p.add_argument(flag(name), type=flag_type(name), choices=FIELDS[name].metadata["choices"], default=None,
                       help=_help(name))
    shown = "; ".join(f"{n}: " + " ".join(f"{flag(k)} {v}" for k, v in o.items()) for n, o in PRESETS.items())
    p.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help=f"{FIELDS['preset'].metadata['help']}: {shown}")
    p.add_argument("--out", required=True, type=str, help=FIELDS["out"].metadata["help"])
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument("--kill-at-step", type=int, default=None, help=argparse.SUPPRESS)  # tests: SIGKILL itself
    return p


def _type_name(kinds) -> str:
    return " or ".join("null" if k is type(None) else k.__name__ for k in kinds)


def _check_type(path: Path, name: str, value) -> None:
    """A config.json value must have its field's type (an int where a float goes: other JSON writers spell 1.0 as 1)."""
    hint = typing.get_type_hints(RunConfig)[name]
    kinds = typing.get_args(hint) or (hint,)
    ok = any(value is None if k is type(None) else
             isinstance(value, (int, float) if k is float else k) and not isinstance(value, bool) for k in kinds)
    if not ok:
        raise ConfigError(f"{path}: field {name!r} is {value!r}, not {_type_name(kinds)} (edited?)")
    choices = FIELDS[name].metadata.get("choices") or (tuple(PRESETS) if name == "preset" else None)
    if choices and value is not None and value not in choices:
        raise ConfigError(f"{path}: field {name!r} is {value!r}, not one of {', '.join(map(repr, choices))}")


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
    a value of the wrong type or outside its choices. The info record is checked by its user (check_model_record)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"cannot read {path}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not valid JSON (not UTF-8 text; damaged?)") from None
    try:
        saved = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path} is not valid JSON (truncated or edited?): {e.msg} at line {e.lineno} "
                          f"column {e.colno}") from None
    if not isinstance(saved, dict):
        raise ConfigError(f"{path} is not a JSON object of settings (edited?)")
    unknown = [k for k in saved if k not in FIELDS and k not in INFO_KEYS]
    if unknown:
        raise ConfigError(f"{path}: unknown field {unknown[0]!r} (edited? the fields are {', '.join(FIELDS)})")
    saved = {**ADDED_FIELDS, **saved}
    missing = [k for k in FIELDS if k not in saved]
    if missing:
        raise ConfigError(f"{path}: field {missing[0]!r} is missing (edited?)")
    for name in FIELDS:
        _check_type(path, name, saved[name])
    return {k: saved[k] for k in FIELDS}, {k: saved[k] for k in INFO_KEYS if k in saved}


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


def resolve(args: argparse.Namespace) -> RunConfig:
    """Flags -> RunConfig: from config.json with --resume, else explicit flags > preset > paper defaults.

    A resumed run's `out` is --out as given, not config.json's "out" (where the run was created)."""
    out = Path(args.out)
    given = {k: v for k, v in vars(args).items() if v is not None and k in SETTINGS + ("preset",)}
    if args.resume:
        path = out / "config.json"
        if not path.is_file():
            raise ConfigError(f"--resume: {path} does not exist (nothing to resume)")
        extra = sorted(set(given) - set(RESUMABLE))
        if extra:
            raise ConfigError(f"--resume takes its settings from {path}; do not pass {', '.join(map(flag, extra))}")
        saved, _ = read(path)
        cfg = RunConfig(**saved | {k: given[k] for k in RESUMABLE if k in given} | {"out": str(out)})
        try:
            check(cfg, spell=lambda name: f"field {name!r}")
        except ConfigError as e:
            raise ConfigError(f"{path}: {e} (edited?)") from None
        message = resolution_error(cfg.resolution, f"{path}: field 'resolution'")
        if message:
            raise ConfigError(message)
        return cfg
    if (out / "config.json").exists():
        raise ConfigError(f"--out {out} already holds a run; pass --resume to continue it or choose another --out")
    if any(name not in given for name in REQUIRED):
        raise ConfigError(f"{' and '.join(map(flag, REQUIRED))} are required (or --resume with an existing --out)")
    cfg = RunConfig(out=str(out), **dict(PAPER) | PRESETS.get(args.preset, {}) | given)
    arch = cfg.arch if cfg.init == "random" else backbones.arch_in(cfg.init)
    if arch in CNN_ARCHS:  # a ResNet cut has a fixed depth: a preset's --blocks does not apply to it
        if "blocks" in given:
            raise ConfigError(f"--blocks keeps ViT blocks; the {arch} backbone is used whole (drop --blocks)")
        cfg = dataclasses.replace(cfg, blocks=None)
    check(cfg)
    return cfg


def random_backbone(cfg: RunConfig) -> backbones.Config:
    """The backbone config of --init random: --arch (default the ViT) with --blocks blocks for the ViT."""
    return backbones.config_for(cfg.arch or "vit", cfg.blocks)


def write(cfg: RunConfig, info: dict) -> None:
    """RUN/config.json: the settings, plus `info` ({"model": ..., "versions": ...}) for the record. Written to a
    temporary sibling and renamed, so a failed write (a full disk) leaves no half file."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    path, tmp = out / "config.json", out / ".config.json.tmp"
    try:
        tmp.write_text(json.dumps(cfg.to_json() | info, indent=2) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
