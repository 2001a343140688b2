"""Shared constants have one definition each: the resolution rule (vitjax.resolution), the refusal exit code
(cli.exit_codes), the classes (vitjax.classes) and the ImageNet normalisation (vitjax.preprocess)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from vitjax import preprocess, resolution, vit
from cli import exit_codes as cli_exit
from vitjax.classes import CLASS_NAMES, IGNORE_COLOUR, voc_colormap

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("convert", "train", "nav", "sim", "vitjax")


@pytest.mark.parametrize("value", [8, 240, 480, 960, np.int64(64)])
def test_accepted_resolutions(value):
    assert resolution.resolution_error(value) is None
    assert resolution.check_resolution(value) == value


@pytest.mark.parametrize("value", [0, -8, 100, 250, 7, True, 240.0, "240"])
def test_refused_resolutions_name_the_flag_and_the_value(value):
    message = f"--resolution must be a positive multiple of 8, got {value}"
    assert resolution.resolution_error(value, "--resolution") == message
    with pytest.raises(ValueError) as e:
        resolution.check_resolution(value, "--resolution")
    assert str(e.value) == message


def test_check_raises_the_callers_error_type():
    class DataError(ValueError):
        pass

    with pytest.raises(DataError, match="^resolution must be a positive multiple of 8, got 36$"):
        resolution.check_resolution(36, error=DataError)


def test_the_rule_is_the_vit_patch():
    assert resolution.PATCH == vit.ViTConfig().patch_size


def test_ignore_colour_is_vocs_void_entry():
    assert tuple(voc_colormap()[255]) == IGNORE_COLOUR
    assert IGNORE_COLOUR not in {tuple(c) for c in voc_colormap(len(CLASS_NAMES))}


def _sources():
    for pkg in PACKAGES:
        yield from sorted((ROOT / pkg).rglob("*.py"))


@pytest.mark.parametrize("pattern, home", [
    (r"^EXIT_REFUSED\s*=", "cli/exit_codes.py"),
    (r"0\.485\s*,\s*0\.456|0\.229\s*,\s*0\.224", "vitjax/preprocess.py"),
    # The class list (sim/labelpass.py keeps a checked copy: tests/test_sim_bridge.py).
    (r"[\"']_background_[\"']\s*,\s*[\"']yellow-lane[\"']", ("vitjax/classes.py", "sim/labelpass.py")),
    (r"=\s*[(\[]?\s*224\s*,\s*224\s*,\s*192", "vitjax/classes.py"),  # assigned (docs may quote it)
])
def test_a_shared_constant_is_spelled_in_its_home_only(pattern, home):
    homes = {home} if isinstance(home, str) else set(home)
    found = {str(p.relative_to(ROOT)) for p in _sources() if re.search(pattern, p.read_text(), re.MULTILINE)}
    assert found <= homes, f"{sorted(found - homes)} spell a constant whose one definition is in {sorted(homes)}"


def test_the_refusal_code_is_argparses():
    import argparse

    with pytest.raises(SystemExit) as e:
        argparse.ArgumentParser().parse_args(["--no-such-flag"])
    assert e.value.code == cli_exit.EXIT_REFUSED


def test_imagenet_constants():
    np.testing.assert_array_equal(preprocess.IMAGENET_MEAN, np.float32([0.485, 0.456, 0.406]))
    np.testing.assert_array_equal(preprocess.IMAGENET_STD, np.float32([0.229, 0.224, 0.225]))
