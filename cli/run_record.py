"""Where a published number came from: the command, the commit and the machine, written beside the data.

Every CLI whose output feeds a README table (nav.bench, nav.evaluate, train.bench_steps, train.evaluate,
convert.parity_report) writes its JSON through `write`, so results/*.json all share these keys:

    {"command": "python -m nav.bench --reps 7 ...", "commit": "<git sha>" | null, "dirty": bool | null,
     "machine": {...}, "date": "2026-12-13T02:41:27Z", ...the CLI's own data}

No torch, no jax backend start-up (a benchmark parent process must not claim a GPU its workers need):
versions come from package metadata, the GPU from nvidia-smi when there is one.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORD_KEYS = ("command", "commit", "dirty", "machine", "date")
# The ISA extensions that decide matmul speed on a CPU (bf16 paths need avx512_bf16 or amx_bf16).
ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def _git(*args: str) -> str | None:
    try:
        proc = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def commit() -> str | None:
    """HEAD of the checkout this code runs from; None outside a git checkout (an installed wheel)."""
    return _git("rev-parse", "HEAD")


# What a measuring script writes as it goes (results/closed_loop.sh: one JSON per row, then the README re-rendered):
# a row measured after another one has been written is still measured with the commit's code.
OUTPUTS = (":(exclude,glob)results/**/*.json", ":(exclude)README.md")


def dirty() -> bool | None:
    """Whether tracked files other than results JSONs and the README differ from HEAD (the numbers then come from
    code that no commit holds)."""
    status = _git("status", "--porcelain", "--untracked-files=no", "--", ".", *OUTPUTS)
    return None if status is None else bool(status)


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _ram_gb() -> float | None:
    try:
        return round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (AttributeError, OSError, ValueError):
        return None


def _gpus() -> list[str]:
    try:
        proc = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                              text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return []
    return [line.strip() for line in proc.stdout.splitlines() if line.strip()] if proc.returncode == 0 else []


def machine() -> dict:
    """{"cpu_model", "cpus" (logical, os.cpu_count), "ram_gb", "isa", "gpus", "platform", "python", "jax",
    "jaxlib"}; fields that cannot be read here are None (cpu_model, isa: Linux /proc/cpuinfo only)."""
    info = {"cpu_model": None, "cpus": os.cpu_count(), "ram_gb": _ram_gb(), "isa": None, "gpus": _gpus(),
            "platform": platform.platform(), "python": platform.python_version(), "jax": _version("jax"),
            "jaxlib": _version("jaxlib")}
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        info["cpu_model"] = platform.processor() or None
        return info
    models = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    flags = next((line.split(":", 1)[1].split() for line in lines if line.startswith("flags")), [])
    info["cpu_model"] = models[0] if models else (platform.processor() or None)
    info["isa"] = [f for f in ISA_FLAGS if f in flags]
    return info


def command(module: str, argv: list[str] | None) -> str:
    """The command line that reproduces this run: `python -m MODULE ARGS` (argv None: this process's own)."""
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join(["python", "-m", module, *map(shlex.quote, map(str, args))])


def record(module: str, argv: list[str] | None) -> dict:
    """The provenance keys (RECORD_KEYS) for a run of `python -m module argv`."""
    now = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    return {"command": command(module, argv), "commit": commit(), "dirty": dirty(), "machine": machine(),
            "date": now.isoformat().replace("+00:00", "Z")}


def write(path, data: dict, module: str, argv: list[str] | None, indent: int = 2) -> dict:
    """Write record(module, argv) followed by `data` as JSON to `path`; returns what was written. Keys of
    `data` named like the record's are replaced by the record's. The parent directory must exist (callers
    decide whether a missing one is an error or is made)."""
    out = record(module, argv) | {k: v for k, v in data.items() if k not in RECORD_KEYS}
    Path(path).write_text(json.dumps(out, indent=indent) + "\n")
    return out
