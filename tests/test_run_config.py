"""train.run_config: the flags, the paper defaults and the presets all come from the RunConfig fields."""

import dataclasses
import importlib.util
import json
import sys

import pytest

from train import run_config as rc

# The paper's recipe as README "Training" states it; written out here so a changed default fails loudly.
README_RECIPE = {"arch": None, "blocks": None, "phase": "both", "head": "mlp", "epochs_head": 200,
                 "epochs_finetune": 200,
                 "epoch_size": 1000, "batch_size": 1, "resolution": 480, "lr_head": 1e-3, "lr_finetune": 1e-4,
                 "compute_dtype": None, "seed": 0, "workers": 4}
NONE_MEANS = {"arch": "default vit", "blocks": "default: all", "compute_dtype": "default float32"}  # what the help says a None default does
NON_SETTING_FLAGS = {"--out", "--resume", "--preset", "--kill-at-step"}


def _parser():
    return rc.parser("doc line\nmore")


def _actions():
    return {a.option_strings[-1]: a for a in _parser()._actions if a.option_strings and a.dest != "help"}


def _resolve(*argv):
    return rc.resolve(_parser().parse_args([str(a) for a in argv]))


def test_the_flags_are_exactly_the_fields_plus_the_non_setting_flags():
    fields = {f.name for f in dataclasses.fields(rc.RunConfig)}
    assert set(_actions()) == {"--" + n.replace("_", "-") for n in fields} | NON_SETTING_FLAGS
    assert set(rc.SETTINGS) == fields - {"out", "preset"}
    settings = {"--" + n.replace("_", "-") for n in rc.SETTINGS}
    assert set(_actions()) - settings == NON_SETTING_FLAGS


def test_setting_flags_default_to_none_and_convert_to_the_field_type():
    args = _parser().parse_args(["--out", "o"])
    assert all(getattr(args, n) is None for n in rc.SETTINGS) and args.preset is None and not args.resume
    args = _parser().parse_args(["--out", "o", "--blocks", "3", "--lr-head", "1e-2", "--epoch-size", "7",
                                 "--phase", "head", "--data", "d"])
    assert (args.blocks, args.lr_head, args.epoch_size, args.phase, args.data) == (3, 0.01, 7, "head", "d")
    assert type(args.blocks) is int and type(args.lr_head) is float
    with pytest.raises(SystemExit):
        _parser().parse_args(["--out", "o", "--head", "conv"])  # choices come from the field


def test_every_field_has_help_and_the_help_shows_the_default():
    assert all(f.metadata["help"].strip() for f in dataclasses.fields(rc.RunConfig))
    actions = _actions()
    for name, default in README_RECIPE.items():
        text = actions["--" + name.replace("_", "-")].help
        assert text.startswith(rc.FIELDS[name].metadata["help"])
        assert f"(default: {default})" in text if default is not None else NONE_MEANS[name] in text
    assert all("required unless --resume" in actions[f].help for f in ("--data", "--init"))
    assert "cpu: --resolution 128 --blocks 3" in actions["--preset"].help


def test_defaults_are_the_papers_recipe():
    assert dict(rc.PAPER) == README_RECIPE
    cfg = rc.RunConfig(data="d", out="o", init="random")
    assert {k: getattr(cfg, k) for k in README_RECIPE} == README_RECIPE and cfg.preset is None
    assert cfg.phases == ("head", "finetune") and cfg.epochs("head") == cfg.epochs("finetune") == 200
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1


def test_no_flags_give_the_paper_recipe(tmp_path):
    cfg = _resolve("--data", "d", "--init", "random", "--out", tmp_path / "r")
    assert cfg == rc.RunConfig(data="d", out=str(tmp_path / "r"), init="random", **README_RECIPE)


def test_preset_overrides_and_explicit_flags_win(tmp_path):
    base = ("--data", "d", "--init", "random", "--out", tmp_path / "r", "--preset", "cpu")
    cfg = _resolve(*base)
    assert (cfg.resolution, cfg.blocks, cfg.epochs_head, cfg.epochs_finetune, cfg.epoch_size) == (128, 3, 5, 2, 200)
    assert (cfg.lr_head, cfg.head, cfg.workers, cfg.preset) == (1e-3, "mlp", 4, "cpu")  # untouched by the preset
    cfg = _resolve(*base, "--resolution", 64, "--blocks", 12, "--seed", 5)
    assert (cfg.resolution, cfg.blocks, cfg.seed, cfg.epochs_head, cfg.epoch_size) == (64, 12, 5, 5, 200)


def test_required_and_invalid_flags_are_refused_with_one_line(tmp_path):
    out = tmp_path / "r"
    with pytest.raises(rc.ConfigError) as e:
        _resolve("--data", "d", "--out", out)
    assert str(e.value) == "--data and --init are required (or --resume with an existing --out)"
    for extra, message in ((("--epochs-head", -1), "--epochs-head must be >= 0"),
                           (("--phase", "head", "--epochs-head", 0), "--phase head needs at least one epoch per phase"),
                           (("--epoch-size", 2, "--batch-size", 3), "--epoch-size 2 must be >= --batch-size 3 >= 1"),
                           (("--blocks", 13), "--blocks must be 1..12, got 13")):
        with pytest.raises(rc.ConfigError) as e:
            _resolve("--data", "d", "--init", "random", "--out", out, *extra)
        assert str(e.value) == message
    _resolve("--data", "d", "--init", "random", "--out", out, "--phase", "finetune", "--epochs-head", 0)  # unused


def test_resume_reads_config_json_and_refuses_non_resumable_flags(tmp_path):
    out = tmp_path / "r"
    cfg = _resolve("--data", "d", "--init", "random", "--out", out, "--preset", "cpu", "--seed", 7)
    rc.write(cfg, {"model": {"init": "random"}, "versions": {"jax": "x"}})
    assert _resolve("--out", out, "--resume") == cfg
    assert _resolve("--out", out, "--resume", "--data", "e", "--workers", 1) == \
        dataclasses.replace(cfg, data="e", workers=1)
    path = out / "config.json"
    with pytest.raises(rc.ConfigError) as e:
        _resolve("--out", out, "--resume", "--seed", 7, "--epochs-head", 5, "--workers", 2)
    assert str(e.value) == f"--resume takes its settings from {path}; do not pass --epochs-head, --seed"
    with pytest.raises(rc.ConfigError) as e:
        _resolve("--out", out, "--resume", "--preset", "cpu")
    assert str(e.value) == f"--resume takes its settings from {path}; do not pass --preset"
    with pytest.raises(rc.ConfigError) as e:
        _resolve("--data", "d", "--init", "random", "--out", out)
    assert str(e.value) == f"--out {out} already holds a run; pass --resume to continue it or choose another --out"
    with pytest.raises(rc.ConfigError) as e:
        _resolve("--out", tmp_path / "none", "--resume")
    assert str(e.value) == f"--resume: {tmp_path / 'none' / 'config.json'} does not exist (nothing to resume)"


def test_a_config_json_of_the_earlier_layout_still_resumes(tmp_path):
    # the keys the code before the single-dataclass rewrite wrote, in its order, plus the record it added
    old = {"data": "d", "out": str(tmp_path), "init": "runs/b", "blocks": 3, "phase": "head", "head": "linear",
           "epochs_head": 5, "epochs_finetune": 2, "epoch_size": 200, "batch_size": 2, "resolution": 128,
           "lr_head": 0.001, "lr_finetune": 0.0001, "seed": 1, "workers": 4, "preset": "cpu"}
    (tmp_path / "config.json").write_text(json.dumps(old | {"model": {}, "versions": {}}))
    cfg = _resolve("--out", tmp_path, "--resume")
    assert cfg.to_json() == old and list(cfg.to_json()) == list(old)


def test_presets_are_checked_against_the_fields():
    for name, overrides in rc.PRESETS.items():
        rc.check_preset(name, overrides)
        assert set(overrides) <= set(rc.PAPER)
    for overrides, message in (({"resolutoin": 64}, "'resolutoin' is not a setting with a default"),
                               ({"out": "x"}, "'out' is not a setting"),
                               ({"data": "x"}, "'data' is not a setting"),
                               ({"resolution": "64"}, "resolution = '64' is not int"),
                               ({"head": "conv"}, "head = 'conv' is not one of")):
        with pytest.raises(rc.ConfigError, match="^preset 'bad': " + message.replace("(", r"\(")):
            rc.check_preset("bad", overrides)


def test_an_unknown_preset_key_fails_at_import(monkeypatch):
    source = open(rc.__file__).read()
    marker = "PRESETS = {\n"
    assert source.count(marker) == 1
    spec = importlib.util.spec_from_loader("run_config_typo", loader=None)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "run_config_typo", module)  # dataclasses look their module up there
    with pytest.raises(ValueError, match="^preset 'typo': 'epochs' is not a setting") as e:
        exec(compile(source.replace(marker, marker + '    "typo": {"epochs": 3},\n'), rc.__file__, "exec"),
             module.__dict__)
    assert type(e.value) is module.ConfigError  # the copy's own class, raised by its import-time check
