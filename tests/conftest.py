"""Shared fixtures: one random DINO-format reference model, its checkpoint, a parity table for the log, and a
simulator on the lane map for the tests that drive it."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Measured max-abs differences, printed at the end of the run (the numbers our notes report).
PARITY: dict[str, float] = {}


@pytest.fixture(scope="session")
def reference():
    torch = pytest.importorskip("torch")
    torch.set_num_threads(os.cpu_count() or 1)
    from convert.torch_reference import random_reference

    return random_reference(depth=12, seed=0)


@pytest.fixture(scope="session")
def dino_pth(reference, tmp_path_factory):
    """The reference weights as a plain DINO backbone state_dict file."""
    import torch

    path = tmp_path_factory.mktemp("ckpt") / "dino_deitsmall8_random.pth"
    torch.save(reference.state_dict(), path)
    return path


@pytest.fixture(scope="module")
def sim():
    """A simulator on the lane map (vitjax_loop) at a 160x120 camera, one per test module; skips, saying why,
    without the simulator venv."""
    from sim import client as simclient

    if not simclient.available():
        pytest.skip("simulator venv missing: run `bash sim/setup.sh`")
    with simclient.SimClient("vitjax_loop", 160, 120) as s:
        yield s


def pytest_terminal_summary(terminalreporter):
    if PARITY:
        terminalreporter.section("measured parity (max abs difference)")
        for name in sorted(PARITY):
            terminalreporter.write_line(f"{name:55s} {PARITY[name]:.3e}")
