"""cli/settings.py: flags, presets, the strict config.json and --resume's rules from one settings dataclass; and
its finite-float rule as train.run and train.pretrain (both built on it) apply it."""

from __future__ import annotations

import dataclasses
import json

import pytest

from cli import settings
from cli.settings import ConfigError, record, setting
from train import run_config
from train import steps
from train.pretrain import config as pretrain_config


@dataclasses.dataclass(frozen=True, kw_only=True)
class Toy:
    data: str = setting(help="the data", resumable=True)
    out: str = record(help="where the run lives")
    lr: float = setting(0.5, help="learning rate")
    steps: int = setting(10, help="steps")
    depth: int | None = setting(None, help="layers (default: all)")
    mode: str = setting("a", choices=("a", "b"), help="mode")
    scale: tuple[float, float] = setting((0.1, 0.9), help="area range", metavar=("MIN", "MAX"))
    fast: bool = setting(False, help="go fast")
    workers: int = setting(2, help="threads", resumable=True)
    preset: str | None = record(None, help="defaults for the flags not given explicitly")


PRESETS = {"small": {"steps": 2, "lr": 1, "scale": (0.2, 0.8)}}


def _schema(presets=PRESETS):
    return settings.Schema(Toy, prog="python -m toy", presets=presets, added={"fast": False}, info_keys=("info",))


SCHEMA = _schema()


def _args(*argv):
    return SCHEMA.parser("toy\nmore").parse_args([str(a) for a in argv])


def _resolve(*argv, **kw):
    return SCHEMA.resolve(_args(*argv), out=str(_args(*argv).out), **kw)


def _refused(message, *argv, **kw):
    with pytest.raises(ConfigError) as e:
        _resolve(*argv, **kw)
    assert str(e.value) == message
    assert "\n" not in str(e.value)


# ---- flags


def test_the_flags_come_from_the_settings_typed_from_their_annotations():
    actions = {a.dest: a for a in SCHEMA.parser("toy")._actions if a.option_strings and a.dest != "help"}
    assert set(actions) == {"data", "lr", "steps", "depth", "mode", "scale", "fast", "workers", "preset", "out",
                            "resume", "kill_at_step"}
    assert SCHEMA.settings == ("data", "lr", "steps", "depth", "mode", "scale", "fast", "workers")
    assert SCHEMA.required == ("data",) and SCHEMA.resumable == ("data", "workers")
    assert dict(SCHEMA.defaults) == {"lr": 0.5, "steps": 10, "depth": None, "mode": "a", "scale": (0.1, 0.9),
                                     "fast": False, "workers": 2}
    args = _args("--out", "o")
    assert all(getattr(args, n) is None for n in SCHEMA.settings) and args.preset is None  # explicit told from not
    args = _args("--out", "o", "--lr", "1e-2", "--steps", 3, "--depth", 4, "--scale", "0.3", "1", "--fast", "true",
                 "--mode", "b")
    assert (args.lr, args.steps, args.depth, args.fast, args.mode) == (0.01, 3, 4, True, "b")
    assert SCHEMA.given(args) == {"lr": 0.01, "steps": 3, "depth": 4, "scale": (0.3, 1.0), "fast": True, "mode": "b"}
    assert _args("--out", "o", "--fast", "no").fast is False
    for bad in (("--fast", "maybe"), ("--mode", "c"), ("--steps", "1.5"), ("--scale", "0.3")):
        with pytest.raises(SystemExit):
            _args("--out", "o", *bad)
    assert actions["scale"].metavar == ("MIN", "MAX") and actions["fast"].metavar == "true|false"


def test_the_help_says_the_default_or_that_the_setting_is_required():
    actions = {a.dest: a for a in SCHEMA.parser("toy")._actions}
    assert actions["data"].help == "the data (required unless --resume)"
    assert actions["lr"].help == "learning rate (default: 0.5)"
    assert actions["scale"].help == "area range (default: 0.1 0.9)"
    assert actions["depth"].help == "layers (default: all)"  # None: the help text says what it means
    assert actions["preset"].help == ("defaults for the flags not given explicitly: small: --steps 2 --lr 1 "
                                      "--scale 0.2 0.8")
    assert actions["out"].help == "where the run lives"


def test_add_flags_puts_chosen_settings_on_another_parser():
    import argparse
    p = argparse.ArgumentParser()
    SCHEMA.add_flags(p, ["lr", "scale"], help=lambda name: f"toy's {name}")
    args = p.parse_args(["--scale", "1", "2"])
    assert (args.lr, args.scale) == (None, [1.0, 2.0])


# ---- presets


@pytest.mark.parametrize("overrides, message", [
    ({"stpes": 3}, "'stpes' is not a setting with a default (one of lr, steps, depth, mode, scale, fast, workers)"),
    ({"data": "x"}, "'data' is not a setting with a default"),
    ({"out": "x"}, "'out' is not a setting with a default"),
    ({"steps": "3"}, "steps = '3' is not int"),
    ({"steps": True}, "steps = True is not int"),
    ({"fast": 1}, "fast = 1 is not bool"),
    ({"scale": (0.1,)}, "scale = (0.1,) is not tuple[float, float]"),
    ({"depth": None}, "depth = None is not int"),
    ({"mode": "c"}, "mode = 'c' is not one of ('a', 'b')"),
    ({"lr": float("nan")}, "lr = nan is not a finite number"),
    ({"scale": (0.1, float("inf"))}, "scale = (0.1, inf) is not a finite number"),
])
def test_a_bad_preset_is_refused_when_the_schema_is_made(overrides, message):
    with pytest.raises(ConfigError) as e:
        _schema({"bad": overrides})
    assert str(e.value).startswith(f"preset 'bad': {message}")


def test_a_non_finite_default_or_a_bad_added_field_is_refused_when_the_schema_is_made():
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Bad:
        lr: float = setting(float("nan"), help="lr")

    with pytest.raises(ConfigError, match=r"^Bad\.lr: the default nan is not a finite float"):
        settings.Schema(Bad, prog="x", presets={})
    for added in ({"nope": 1}, {"steps": "10"}):
        with pytest.raises(ConfigError, match="^Toy: added field"):
            settings.Schema(Toy, prog="x", presets={}, added=added)


def test_explicit_flags_win_over_the_preset_over_the_defaults(tmp_path):
    cfg = _resolve("--data", "d", "--out", tmp_path / "r")
    assert cfg == Toy(data="d", out=str(tmp_path / "r"))
    cfg = _resolve("--data", "d", "--out", tmp_path / "r", "--preset", "small", "--steps", 5)
    assert (cfg.steps, cfg.lr, cfg.scale, cfg.mode, cfg.preset) == (5, 1.0, (0.2, 0.8), "a", "small")
    assert type(cfg.lr) is float  # a preset's int where a float goes is held as a float


# ---- config.json


def _written(tmp_path, **changes) -> tuple:
    out = tmp_path / "run"
    cfg = _resolve("--data", "d", "--out", out, "--preset", "small")
    data = dataclasses.asdict(cfg) | {"info": {"kept": True}}
    settings.write_json(out / "config.json", data)
    return out / "config.json", cfg, data


def test_read_gives_back_what_was_written_with_the_info_records(tmp_path):
    path, cfg, data = _written(tmp_path)
    values, info = SCHEMA.read(path)
    assert Toy(**values) == cfg and info == {"info": {"kept": True}}
    assert json.loads(path.read_text())["scale"] == [0.2, 0.8] and values["scale"] == (0.2, 0.8)
    assert sorted(p.name for p in path.parent.iterdir()) == ["config.json"]  # no temporary left


@pytest.mark.parametrize("edit, message", [
    (lambda text, d: text[: len(text) // 2], "{path} is not valid JSON (truncated or edited?): "),
    (lambda text, d: b"\xff\xfe", "{path} is not valid JSON (not UTF-8 text; damaged?)"),
    (lambda text, d: "[]", "{path} is not a JSON object of settings (edited?)"),
    (lambda text, d: d | {"sede": 1}, "{path}: unknown field 'sede' (edited? the fields are data, out, lr, steps, "
                                      "depth, mode, scale, fast, workers, preset)"),
    (lambda text, d: {k: v for k, v in d.items() if k != "steps"}, "{path}: field 'steps' is missing (edited?)"),
    (lambda text, d: d | {"steps": "2"}, "{path}: field 'steps' is '2', not int (edited?)"),
    (lambda text, d: d | {"steps": True}, "{path}: field 'steps' is True, not int (edited?)"),
    (lambda text, d: d | {"steps": 2.0}, "{path}: field 'steps' is 2.0, not int (edited?)"),
    (lambda text, d: d | {"depth": "3"}, "{path}: field 'depth' is '3', not int or null (edited?)"),
    (lambda text, d: d | {"fast": 0}, "{path}: field 'fast' is 0, not bool (edited?)"),
    (lambda text, d: d | {"scale": [0.1]}, "{path}: field 'scale' is [0.1], not tuple[float, float] (edited?)"),
    (lambda text, d: d | {"mode": "c"}, "{path}: field 'mode' is 'c', not one of 'a', 'b'"),
    (lambda text, d: d | {"preset": "large"}, "{path}: field 'preset' is 'large', not one of 'small'"),
    (lambda text, d: d | {"lr": float("nan")}, "{path}: field 'lr' is nan, not a finite number (edited?)"),
    (lambda text, d: d | {"lr": float("-inf")}, "{path}: field 'lr' is -inf, not a finite number (edited?)"),
    (lambda text, d: d | {"scale": [0.1, float("inf")]},
     "{path}: field 'scale' is [0.1, inf], not a finite number (edited?)"),
])
def test_read_refuses_a_damaged_or_edited_file_with_one_line_naming_it(tmp_path, edit, message):
    path, _, data = _written(tmp_path)
    del data["info"]
    edited = edit(path.read_text(), data)
    if isinstance(edited, bytes):
        path.write_bytes(edited)
    else:
        path.write_text(edited if isinstance(edited, str) else json.dumps(edited))  # json writes NaN, Infinity
    with pytest.raises(ConfigError) as e:
        SCHEMA.read(path)
    assert str(e.value).startswith(message.format(path=path)) and "\n" not in str(e.value)


def test_read_accepts_an_int_for_a_float_null_for_an_optional_and_fills_an_added_field(tmp_path):
    path, _, data = _written(tmp_path)
    del data["info"], data["fast"]  # a file from before "fast" was a setting, without the info record
    path.write_text(json.dumps(data | {"lr": 2, "depth": None}))
    values, info = SCHEMA.read(path)
    assert values["lr"] == 2.0 and type(values["lr"]) is float and values["depth"] is None
    assert values["fast"] is False and info == {}
    with pytest.raises(ConfigError, match="cannot read .*nowhere.json"):
        SCHEMA.read(tmp_path / "nowhere.json")


def test_write_json_leaves_the_previous_file_when_the_write_fails(tmp_path):
    path = tmp_path / "config.json"
    settings.write_json(path, {"a": 1})
    with pytest.raises(TypeError):
        settings.write_json(path, {"a": object()})
    assert json.loads(path.read_text()) == {"a": 1} and [p.name for p in tmp_path.iterdir()] == ["config.json"]


# ---- --resume


def test_resume_takes_the_settings_from_config_json_and_only_resumable_flags(tmp_path):
    path, cfg, _ = _written(tmp_path)
    out = path.parent
    assert _resolve("--out", out, "--resume") == cfg
    assert _resolve("--out", out, "--resume", "--data", "e", "--workers", 1) == \
        dataclasses.replace(cfg, data="e", workers=1)
    _refused(f"--resume takes its settings from {path}; do not pass --lr, --steps", "--out", out, "--resume",
             "--steps", 3, "--lr", 1, "--workers", 1)
    _refused(f"--resume takes its settings from {path}; do not pass --preset", "--out", out, "--resume",
             "--preset", "small")
    _refused(f"--resume: {tmp_path / 'none' / 'config.json'} does not exist (nothing to resume)",
             "--out", tmp_path / "none", "--resume")
    _refused(f"--out {out} already holds a run; pass --resume to continue it or choose another --out",
             "--data", "d", "--out", out)
    _refused("--data is required (or --resume with an existing --out)", "--out", tmp_path / "new")


def test_resume_checks_the_saved_settings_before_the_flags_replace_theirs(tmp_path):
    path, cfg, _ = _written(tmp_path)
    seen = []
    resumed = _resolve("--out", path.parent, "--resume", "--workers", 7,
                       check_saved=lambda where, saved: seen.append((where, saved)))
    assert seen == [(path, cfg)] and resumed.workers == 7
    moved = tmp_path / "moved"
    path.parent.rename(moved)
    assert _resolve("--out", moved, "--resume").out == str(moved)  # fixed fields win over the file


# ---- finite floats


@pytest.mark.parametrize("argv, message", [
    (("--lr", "nan"), "--lr must be a finite number, got nan"),
    (("--lr", "inf"), "--lr must be a finite number, got inf"),
    (("--lr=-Infinity",), "--lr must be a finite number, got -inf"),
    (("--scale", "nan", "1"), "--scale must be finite numbers, got nan 1.0"),
])
def test_a_non_finite_float_flag_is_refused_naming_the_flag(tmp_path, argv, message):
    _refused(message, "--data", "d", "--out", tmp_path / "r", *argv)


def _run_args(*argv):
    return run_config.parser("doc").parse_args([str(a) for a in argv])


def _pretrain_args(*argv):
    return pretrain_config.parser("doc").parse_args([str(a) for a in argv])


@pytest.mark.parametrize("flags, message", [
    (("--lr-head", "nan"), "--lr-head must be a finite number, got nan"),
    (("--lr-finetune", "inf"), "--lr-finetune must be a finite number, got inf"),
])
def test_train_run_refuses_a_non_finite_learning_rate(tmp_path, flags, message):
    with pytest.raises(ConfigError) as e:
        run_config.resolve(_run_args("--data", "d", "--init", "random", "--out", tmp_path / "r", *flags))
    assert str(e.value) == message


def test_train_run_refuses_a_non_finite_value_in_config_json(tmp_path):
    out = tmp_path / "r"
    cfg = run_config.resolve(_run_args("--data", "d", "--init", "random", "--out", out, "--preset", "cpu"))
    run_config.write(cfg, {"model": {}, "versions": {}})
    path = out / "config.json"
    path.write_text(path.read_text().replace('"lr_head": 0.001', '"lr_head": NaN'))
    with pytest.raises(ConfigError) as e:
        run_config.read(path)
    assert str(e.value) == f"{path}: field 'lr_head' is nan, not a finite number (edited?)"
    with pytest.raises(ConfigError) as e:
        run_config.resolve(_run_args("--out", out, "--resume"))
    assert str(e.value) == f"{path}: field 'lr_head' is nan, not a finite number (edited?)"


@pytest.mark.parametrize("flags, message", [
    (("--lr", "nan"), "--lr must be a finite number, got nan"),
    (("--momentum-teacher", "inf"), "--momentum-teacher must be a finite number, got inf"),
    (("--global-crops-scale", "0.4", "inf"), "--global-crops-scale must be finite numbers, got 0.4 inf"),
])
def test_train_pretrain_refuses_a_non_finite_float(tmp_path, flags, message):
    with pytest.raises(ConfigError) as e:
        pretrain_config.resolve(_pretrain_args("--frames", "f", "--init", "random", "--out", tmp_path / "r", *flags))
    assert str(e.value) == message


def test_train_pretrain_refuses_a_non_finite_value_in_config_json(tmp_path):
    cfg = pretrain_config.resolve(_pretrain_args("--frames", "f", "--init", "random", "--out", tmp_path,
                                                 "--preset", "cpu"))
    pretrain_config.write(cfg, tmp_path)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {"teacher_temp": float("inf")}))
    with pytest.raises(ConfigError) as e:
        pretrain_config.read(path)
    assert str(e.value) == f"{path}: field 'teacher_temp' is inf, not a finite number (edited?)"


# ---- the two commands' settings on the framework


def test_train_pretrain_reads_strictly_and_resumes_with_only_resumable_flags(tmp_path):
    cfg = pretrain_config.resolve(_pretrain_args("--frames", "f", "--init", "random", "--out", tmp_path,
                                                 "--preset", "cpu", "--mask-ratio", "0.2", "0.4"))
    assert cfg.mask_ratio == (0.2, 0.4) and cfg.blocks == 3 and cfg.workers == 2
    pretrain_config.write(cfg, tmp_path)
    path = tmp_path / "config.json"
    assert pretrain_config.read(path) == cfg
    resumed = pretrain_config.resolve(_pretrain_args("--out", tmp_path, "--resume", "--workers", "1"))
    assert resumed == dataclasses.replace(cfg, workers=1)
    with pytest.raises(ConfigError) as e:  # a resumable flag is checked as a flag
        pretrain_config.resolve(_pretrain_args("--out", tmp_path, "--resume", "--workers", "0"))
    assert str(e.value) == "--workers must be >= 1, got 0"
    with pytest.raises(ConfigError) as e:
        pretrain_config.resolve(_pretrain_args("--out", tmp_path, "--resume", "--epochs", "3", "--bf16", "true"))
    assert str(e.value) == f"--resume takes its settings from {path}; do not pass --bf16, --epochs"
    saved = json.loads(path.read_text())
    for edit, message in (({"hue": 0.7}, f"{path}: --hue must be in [0, 0.5], got 0.7 (edited?)"),
                          ({"epochs": "10"}, f"{path}: field 'epochs' is '10', not int (edited?)"),
                          ({"preset": "gpu"}, f"{path}: field 'preset' is 'gpu', not one of 'cpu', 'dino-vits8'")):
        path.write_text(json.dumps(saved | edit))
        with pytest.raises(ConfigError) as e:
            pretrain_config.resolve(_pretrain_args("--out", tmp_path, "--resume"))
        assert str(e.value) == message
    with pytest.raises(ConfigError) as e:
        pretrain_config.resolve(_pretrain_args("--init", "random", "--out", tmp_path / "new"))
    assert str(e.value) == "--frames and --init are required (or --resume with an existing --out)"


def test_both_commands_share_the_framework():
    assert run_config.ConfigError is pretrain_config.ConfigError is ConfigError
    assert isinstance(run_config.SCHEMA, settings.Schema) and isinstance(pretrain_config.SCHEMA, settings.Schema)
    assert run_config.PAPER["lr_head"] == steps.LR["head"] and run_config.PAPER["lr_finetune"] == steps.LR["finetune"]
    flags = {a.dest: a for a in pretrain_config.parser("doc")._actions}
    assert flags["norm_last_layer"].metavar == "true|false" and flags["mask_ratio"].nargs == 2
    assert set(pretrain_config.ADDED_FIELDS) <= set(pretrain_config.FIELDS)


def test_a_typo_in_a_train_pretrain_preset_fails_at_import(monkeypatch):
    import importlib.util
    import sys
    source = open(pretrain_config.__file__).read()
    marker = 'PRESETS = {"cpu": {'
    assert source.count(marker) == 1
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader("pretrain_config_typo", loader=None))
    monkeypatch.setitem(sys.modules, "pretrain_config_typo", module)  # dataclasses look their module up there
    with pytest.raises(ConfigError, match="^preset 'cpu': 'epoch' is not a setting with a default"):
        exec(compile(source.replace(marker, marker + '"epoch": 3, '), pretrain_config.__file__, "exec"),
             module.__dict__)
