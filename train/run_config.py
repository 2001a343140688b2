"""The settings of a training run: one dataclass from which the CLI flags, the paper defaults and the presets derive.

Each `RunConfig` field is spelled once, with its default (the paper's recipe) and its help text; `parser()` builds
the flags from the fields, `PAPER` reads the defaults off them, and `PRESETS` only lists overrides, checked
against the fields at import. `--preset cpu` changes only the defaults of flags not given explicitly. RUN/config.json
is `dataclasses.asdict(RunConfig)` plus a record of the model and versions; `--resume` reads it back.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from pathlib import Path

_MISSING = dataclasses.MISSING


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
    out: str = _record(help="run directory")
    init: str = _setting(help="backbone dir (python -m convert.dino_to_flax), a run dir, or random")
    blocks: int | None = _setting(None, help="keep the first N backbone blocks (default: all)")
    phase: str = _setting("both", choices=("head", "finetune", "both"),
                          help="both: head, then finetune from the best head checkpoint")
    head: str = _setting("mlp", choices=("mlp", "linear"), help="mlp: 384-200-100-C; linear: 384-C")
    epochs_head: int = _setting(200, help="epochs of the head phase, backbone frozen")
    epochs_finetune: int = _setting(200, help="epochs of the finetune phase, everything trainable")
    epoch_size: int = _setting(1000, help="images per epoch, drawn with replacement")
    batch_size: int = _setting(1, help="split over the devices when divisible")
    resolution: int = _setting(480, help="square training input, a multiple of 8")
    lr_head: float = _setting(1e-3, help="Adam learning rate of the head phase")
    lr_finetune: float = _setting(1e-4, help="AdamW (weight decay 0.01) learning rate of the finetune phase")
    seed: int = _setting(0, help="init, data order and augmentations")
    workers: int = _setting(4, help="host threads preparing batches", resumable=True)
    preset: str | None = _record(None, help="defaults for the flags not given explicitly")

    @property
    def phases(self) -> tuple[str, ...]:
        return ("head", "finetune") if self.phase == "both" else (self.phase,)

    def epochs(self, phase: str) -> int:
        return self.epochs_head if phase == "head" else self.epochs_finetune

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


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


# Trains on the bundled simulator dataset in a few minutes on a small CPU: 3 blocks at 128x128 (256 patches).
PRESETS = {
    "cpu": {"resolution": 128, "blocks": 3, "epochs_head": 5, "epochs_finetune": 2, "epoch_size": 200},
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


def resolve(args: argparse.Namespace) -> RunConfig:
    """Flags -> RunConfig: from config.json with --resume, else explicit flags > preset > paper defaults."""
    out = Path(args.out)
    given = {k: v for k, v in vars(args).items() if v is not None and k in SETTINGS + ("preset",)}
    if args.resume:
        path = out / "config.json"
        if not path.is_file():
            raise ConfigError(f"--resume: {path} does not exist (nothing to resume)")
        extra = sorted(set(given) - set(RESUMABLE))
        if extra:
            raise ConfigError(f"--resume takes its settings from {path}; do not pass {', '.join(map(flag, extra))}")
        saved = {k: v for k, v in json.loads(path.read_text()).items() if k not in INFO_KEYS}
        saved |= {k: given[k] for k in RESUMABLE if k in given}
        return RunConfig(**saved)
    if (out / "config.json").exists():
        raise ConfigError(f"--out {out} already holds a run; pass --resume to continue it or choose another --out")
    if any(name not in given for name in REQUIRED):
        raise ConfigError(f"{' and '.join(map(flag, REQUIRED))} are required (or --resume with an existing --out)")
    cfg = RunConfig(out=str(out), **dict(PAPER) | PRESETS.get(args.preset, {}) | given)
    for name in ("epochs_head", "epochs_finetune"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{flag(name)} must be >= 0")
    if any(cfg.epochs(p) == 0 for p in cfg.phases):
        raise ConfigError(f"--phase {cfg.phase} needs at least one epoch per phase")
    if cfg.epoch_size < cfg.batch_size or cfg.batch_size < 1:
        raise ConfigError(f"--epoch-size {cfg.epoch_size} must be >= --batch-size {cfg.batch_size} >= 1")
    if cfg.blocks is not None and not 1 <= cfg.blocks <= 12:
        raise ConfigError(f"--blocks must be 1..12, got {cfg.blocks}")
    return cfg


def write(cfg: RunConfig, info: dict) -> None:
    """RUN/config.json: the settings, plus `info` ({"model": ..., "versions": ...}) for the record."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_json() | info, indent=2) + "\n")
