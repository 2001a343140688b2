"""Shared fixtures: one random DINO-format reference model, its checkpoint, a parity table for the log, and a
simulator on the lane map for the tests that drive it."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# One persistent XLA compilation cache for the whole suite, its xdist workers and every subprocess they start
# (the CLIs under test inherit os.environ): a computation compiled once is read back by every later process.
# It lives in the checkout (build/ is git-ignored), so a fresh clone starts cold and a run measures that.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / "build" / "jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# The slowest test files (by CI's --durations) run first: xdist's --dist loadfile hands out whole files in
# collection order, and a long file started last would keep one worker busy while the other has nothing left.
SLOW_FIRST = ("test_harness", "test_hostile_train", "test_privileged", "test_pretrain", "test_vit",
              "test_segmenter_cnn", "test_bench_peers", "test_dino_step", "test_notebook", "test_train_steps",
              "test_duckiebot", "test_bench", "test_sim_bridge", "test_incidents", "test_hostile_pretrain",
              "test_resnet", "test_layouts")


def pytest_collection_modifyitems(items):
    rank = {name: k for k, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).stem, len(rank)))  # stable: in-file order kept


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


def pytest_sessionfinish(session):
    """Under xdist a worker hands its parity numbers to the controller, which prints them all."""
    if hasattr(session.config, "workeroutput"):
        session.config.workeroutput["parity"] = dict(PARITY)


@pytest.hookimpl(optionalhook=True)  # an xdist hook: absent without xdist
def pytest_testnodedown(node, error):
    PARITY.update(getattr(node, "workeroutput", {}).get("parity", {}))


def pytest_terminal_summary(terminalreporter):
    if PARITY:
        terminalreporter.section("measured parity (max abs difference)")
        for name in sorted(PARITY):
            terminalreporter.write_line(f"{name:55s} {PARITY[name]:.3e}")
