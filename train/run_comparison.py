"""What the comparisons of train.run runs share (train.dtype_compare, train.pretrain.ssl_compare): the training
command run as a child process, the test scores read back from its run directory, and their error type."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from train.scoring import training_time

SCORES = ("miou", "macc", "f1", "acc", "patches")


class CompareError(ValueError):
    """A bad comparison setting; the message is one line."""


def train_run(argv: list[str]) -> int:
    """`python -m train.run ARGV` in a child process (this one's stdio and directory); its exit code."""
    return subprocess.run([sys.executable, "-m", "train.run", *argv]).returncode


def head_result(run_dir: Path) -> dict:
    """The scores train.run wrote to RUN/test_metrics.json, with the best epoch and the training time."""
    path = run_dir / "test_metrics.json"
    try:
        test = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CompareError(f"cannot read {path}: {e}") from None
    return {k: test[k] for k in SCORES} | {"epoch": test["epoch"], "training": training_time(run_dir)}
