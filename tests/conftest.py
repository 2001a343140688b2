"""Shared fixtures: one random DINO-format reference model, its checkpoint, and a parity table for the log."""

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


def pytest_terminal_summary(terminalreporter):
    if PARITY:
        terminalreporter.section("measured parity (max abs difference)")
        for name in sorted(PARITY):
            terminalreporter.write_line(f"{name:55s} {PARITY[name]:.3e}")
