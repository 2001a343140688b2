"""A command's settings as one frozen dataclass, from which its flags, defaults, presets and config.json derive.

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Config:
        data: str = setting(help="the dataset", resumable=True)          # no default: required unless --resume
        lr: float = setting(1e-3, help="learning rate")
        scale: tuple[float, float] = setting((0.4, 1.0), help="crop area range", metavar=("MIN", "MAX"))
        preset: str | None = record(None, help="defaults for the flags not given explicitly")

    SCHEMA = Schema(Config, prog="python -m x", presets={"cpu": {"lr": 1e-2}}, added={"scale": (0.4, 1.0)})
    cfg = SCHEMA.resolve(SCHEMA.parser(__doc__).parse_args(argv))   # then the command's own value rules

The rules, the same for every command (train.run's RunConfig, train.pretrain's PretrainConfig):
- a `setting` gets a flag `--name-with-dashes` typed from its annotation (`X | None` -> X, `tuple[float, float]`
  -> two values, bool -> true|false), default None: an explicit flag is told from one left to the preset or the
  default. A `record` is kept in config.json without a flag of its own ("out", "preset": parser() adds those,
  with --resume and the hidden --kill-at-step).
- a preset changes only settings with a default, to values of their type; checked when the Schema is made, so
  a typo in one fails at import.
- config.json is read strictly: valid JSON, an object, no unknown field, no missing one (a field added after runs
  were written reads as the value those runs had, `added`), each value of its field's type (an int where a float
  goes, as other JSON writers spell 1.0; a bool is never an int) and among its choices.
- every float is finite: a default, a preset, a flag (`--lr must be a finite number, got nan`), a config.json value.
- resolve: with --resume the settings come from config.json and only the resumable flags may be given; otherwise
  explicit flags > preset > defaults, the settings without a default required.
- config.json is written whole or not at all (`write_json`).
Each refusal is a ConfigError of one line naming the flag, the preset or the file and field.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import types
import typing
from pathlib import Path

from vitjax.atomic_dir import write_whole

MISSING = dataclasses.MISSING
CONFIG_FILE = "config.json"  # in the run directory (--out)


class ConfigError(ValueError):
    """A bad flag, preset or config.json; the message is one line."""


def setting(default=MISSING, *, help: str, choices: tuple | None = None, resumable: bool = False,
            metavar=None) -> dataclasses.Field:
    """A setting: it gets a --flag. No default = required unless --resume.

    resumable: --resume may change it (where the data lives, host threads): it does not alter the results."""
    return dataclasses.field(default=default, metadata={"setting": True, "help": help, "choices": choices,
                                                        "resumable": resumable, "metavar": metavar})


def record(default=MISSING, *, help: str) -> dataclasses.Field:
    """Kept in config.json but not a setting: no flag is made for it (parser() adds --out and --preset itself)."""
    return dataclasses.field(default=default, metadata={"setting": False, "help": help, "choices": None,
                                                        "resumable": False, "metavar": None})


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def parse_bool(text: str) -> bool:
    """argparse's type of a bool flag: true|false (also 1/0, yes/no, on/off)."""
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {text!r}")


# ---------------------------------------------------------------- types of values


def _kinds(hint) -> tuple:
    """The members of a union annotation (`int | None` -> (int, NoneType)), or the annotation alone."""
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        return typing.get_args(hint)
    return (hint,)


def _name(kind) -> str:
    if kind is type(None):
        return "null"
    if typing.get_origin(kind) is tuple:
        return f"tuple[{', '.join(map(_name, typing.get_args(kind)))}]"
    return kind.__name__


def _matches(value, kind) -> bool:
    """`value` is of `kind`: an int where a float goes, never a bool where a number goes, a list or tuple of the
    right length and item types where a tuple goes (JSON has lists only)."""
    if kind is type(None):
        return value is None
    if typing.get_origin(kind) is tuple:
        items = typing.get_args(kind)
        return isinstance(value, (list, tuple)) and len(value) == len(items) and all(map(_matches, value, items))
    if kind is bool:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    return isinstance(value, (int, float) if kind is float else kind)


def _fits(value, hint) -> bool:
    """`value` is of one of the members of the annotation `hint`."""
    return any(_matches(value, kind) for kind in _kinds(hint))


def _coerce(value, hint):
    """`value` (of the type `hint`, see _matches) as the field holds it: floats as float, tuples as tuple."""
    for kind in _kinds(hint):
        if _matches(value, kind):
            if kind is float:
                return float(value)
            if typing.get_origin(kind) is tuple:
                return tuple(_coerce(v, item) for v, item in zip(value, typing.get_args(kind)))
            return value
    return value


def _finite(value) -> bool:
    if isinstance(value, (list, tuple)):
        return all(map(_finite, value))
    return not isinstance(value, float) or math.isfinite(value)


def _spelled(value) -> str:
    """A value as it is typed on the command line (a tuple as its items)."""
    return " ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


# ---------------------------------------------------------------- one command's settings


class Schema:
    """The machinery of one settings dataclass `cls` (frozen, kw_only; its fields made by `setting`/`record`).

    prog: the command ("python -m train.run"); presets: {name: {setting: value}}, checked here; added: {field:
    the value a config.json from before the field reads as}; info_keys: other top-level keys config.json may hold
    (records for the command's own checks, returned by read, not settings)."""

    def __init__(self, cls, *, prog: str, presets: dict, added: dict | None = None, info_keys: tuple = ()):
        self.cls, self.prog, self.presets = cls, prog, presets
        self.fields = {f.name: f for f in dataclasses.fields(cls)}
        self.hints = typing.get_type_hints(cls)
        self.settings = tuple(n for n, f in self.fields.items() if f.metadata["setting"])
        self.required = tuple(n for n in self.settings if self.fields[n].default is MISSING)
        self.defaults = types.MappingProxyType({n: self.fields[n].default for n in self.settings
                                                if n not in self.required})
        self.resumable = tuple(n for n in self.settings if self.fields[n].metadata["resumable"])
        self.added = types.MappingProxyType(dict(added or {}))
        self.info_keys = tuple(info_keys)
        for name, value in self.defaults.items():
            if not _fits(value, self.hints[name]) or not _finite(value):
                raise ConfigError(f"{cls.__name__}.{name}: the default {value!r} is not a finite "
                                  f"{' or '.join(map(_name, _kinds(self.hints[name])))}")
        for name, value in self.added.items():
            if name not in self.fields or not _fits(value, self.hints[name]):
                raise ConfigError(f"{cls.__name__}: added field {name} = {value!r} is not a field of its type")
        for name, overrides in presets.items():
            self.check_preset(name, overrides)  # a typo in a preset fails at import, not silently at train time

    # ---- flags

    def flag_type(self, name: str):
        """The field's annotation without its `| None`: what a flag's text converts to."""
        kinds = [k for k in _kinds(self.hints[name]) if k is not type(None)]
        return kinds[0]

    def help(self, name: str) -> str:
        f = self.fields[name]
        if f.default is MISSING:
            return f"{f.metadata['help']} (required unless --resume)"
        if f.default is None:  # the help text says what None means (e.g. blocks: all)
            return f.metadata["help"]
        return f"{f.metadata['help']} (default: {_spelled(f.default)})"

    def add_flags(self, parser: argparse.ArgumentParser, names, help=None) -> None:
        """The flags of the settings `names` on `parser`, default None (not given); help(name) their help text."""
        for name in names:
            meta, kind = self.fields[name].metadata, self.flag_type(name)
            kw = {"default": None, "help": (help or self.help)(name)}
            if typing.get_origin(kind) is tuple:
                items = typing.get_args(kind)
                kw.update(type=items[0], nargs=len(items))
            elif kind is bool:
                kw.update(type=parse_bool, metavar="true|false")
            else:
                kw["type"] = kind
            if meta["choices"]:
                kw["choices"] = meta["choices"]
            if meta["metavar"]:
                kw["metavar"] = meta["metavar"]
            parser.add_argument(flag(name), **kw)

    def parser(self, doc: str) -> argparse.ArgumentParser:
        """The command's parser: a flag per setting, --preset (when the dataclass has a "preset" field), --out,
        --resume and the hidden --kill-at-step (tests: the run SIGKILLs itself there)."""
        p = argparse.ArgumentParser(prog=self.prog, description=doc.split("\n")[0])
        self.add_flags(p, self.settings)
        if "preset" in self.fields:
            shown = "; ".join(f"{n}: " + " ".join(f"{flag(k)} {_spelled(v)}" for k, v in o.items())
                              for n, o in self.presets.items())
            p.add_argument("--preset", choices=sorted(self.presets), default=None,
                           help=f"{self.fields['preset'].metadata['help']}: {shown}")
        out = self.fields["out"].metadata["help"] if "out" in self.fields else "run directory"
        p.add_argument("--out", required=True, type=str, help=out)
        p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
        p.add_argument("--kill-at-step", type=int, default=None, help=argparse.SUPPRESS)
        return p

    def given(self, args: argparse.Namespace) -> dict:
        """The settings (and --preset) given explicitly on the command line, as the fields hold them."""
        names = self.settings + (("preset",) if "preset" in self.fields else ())
        return {k: _coerce(v, self.hints[k]) for k, v in vars(args).items() if k in names and v is not None}

    def check_finite(self, values: dict, spell=flag) -> None:
        """Every float (and float tuple) of `values` is finite; `spell(name)` names the setting in the message."""
        for name, value in values.items():
            if not _finite(value):
                what = "finite numbers" if isinstance(value, (list, tuple)) else "a finite number"
                raise ConfigError(f"{spell(name)} must be {what}, got {_spelled(value)}")

    def check_preset(self, name: str, overrides: dict) -> None:
        """A preset may change only settings that have a default, with finite values of the field's type."""
        for key, value in overrides.items():
            if key not in self.defaults:
                raise ConfigError(f"preset {name!r}: {key!r} is not a setting with a default "
                                  f"(one of {', '.join(self.defaults)})")
            kind = self.flag_type(key)
            if not _matches(value, kind):
                raise ConfigError(f"preset {name!r}: {key} = {value!r} is not {_name(kind)}")
            if not _finite(value):
                raise ConfigError(f"preset {name!r}: {key} = {value!r} is not a finite number")
            choices = self.fields[key].metadata["choices"]
            if choices and value not in choices:
                raise ConfigError(f"preset {name!r}: {key} = {value!r} is not one of {choices}")

    # ---- config.json

    def _choices(self, name: str):
        return self.fields[name].metadata["choices"] or (tuple(self.presets) if name == "preset" else None)

    def _value(self, path: Path, name: str, value):
        """A config.json value checked against its field: returned as the field holds it, or refused naming it."""
        kinds = _kinds(self.hints[name])
        if not _fits(value, self.hints[name]):
            raise ConfigError(f"{path}: field {name!r} is {value!r}, not {' or '.join(map(_name, kinds))} (edited?)")
        if not _finite(value):
            raise ConfigError(f"{path}: field {name!r} is {value!r}, not a finite number (edited?)")
        choices = self._choices(name)
        if choices and value is not None and value not in choices:
            raise ConfigError(f"{path}: field {name!r} is {value!r}, not one of {', '.join(map(repr, choices))}")
        return _coerce(value, self.hints[name])

    def read(self, path) -> tuple[dict, dict]:
        """config.json -> (values by field name, {info key: its record}), checked strictly (module docstring).

        Refused, naming the file and the field: unreadable, not JSON (e.g. truncated), not an object, an unknown
        or a missing field, a value of the wrong type, not finite or outside its choices. The info records are
        checked by their user."""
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
        unknown = [k for k in saved if k not in self.fields and k not in self.info_keys]
        if unknown:
            raise ConfigError(f"{path}: unknown field {unknown[0]!r} (edited? the fields are {', '.join(self.fields)})")
        saved = {**self.added, **saved}
        missing = [k for k in self.fields if k not in saved]
        if missing:
            raise ConfigError(f"{path}: field {missing[0]!r} is missing (edited?)")
        values = {name: self._value(path, name, saved[name]) for name in self.fields}
        return values, {k: saved[k] for k in self.info_keys if k in saved}

    # ---- flags -> settings

    def resolve(self, args: argparse.Namespace, *, check_saved=None, **fixed):
        """Flags -> the dataclass: from --out's config.json with --resume, else explicit flags > preset > defaults.

        fixed: fields set whatever the flags or the file say (train.run's "out": where the run lives now).
        check_saved(path, cfg): the command's checks of a resumed run's settings as config.json holds them, before
        the resumable flags given replace theirs. The command checks the result with its own rules."""
        out = Path(args.out)
        path = out / CONFIG_FILE
        given = self.given(args)
        if args.resume:
            if not path.is_file():
                raise ConfigError(f"--resume: {path} does not exist (nothing to resume)")
            extra = sorted(set(given) - set(self.resumable))
            if extra:
                raise ConfigError(f"--resume takes its settings from {path}; do not pass {', '.join(map(flag, extra))}")
            self.check_finite(given)
            values, _ = self.read(path)
            saved = self.cls(**values | fixed)
            if check_saved is not None:
                check_saved(path, saved)
            return dataclasses.replace(saved, **given)
        if path.exists():
            raise ConfigError(f"--out {out} already holds a run; pass --resume to continue it or choose another --out")
        if any(name not in given for name in self.required):
            verb = "is" if len(self.required) == 1 else "are"
            raise ConfigError(f"{' and '.join(map(flag, self.required))} {verb} required (or --resume with an "
                              "existing --out)")
        self.check_finite(given)
        values = dict(self.defaults) | self.presets.get(given.get("preset"), {}) | given | fixed
        return self.cls(**{k: _coerce(v, self.hints[k]) for k, v in values.items()})


def write_json(path, data: dict) -> None:
    """`data` as indented JSON at `path`, through a temporary sibling renamed over it: a failed write (a full disk)
    leaves no half file. The caller holds the directory (a locked run directory)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_whole(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2) + "\n"))
