"""What every results table shares: reading a results JSON, number formats, and the machine and origin lines.
Standard library only, as results/render.py."""

from __future__ import annotations

import json
import re
from pathlib import Path

ISA_NAMES = {"avx512_bf16": "AVX512-BF16", "amx_bf16": "AMX"}  # what decides the bf16 speed-up


class ResultsError(ValueError):
    """A results file is missing or lacks what a table needs; the message names the file."""


READ: list[Path] = []  # the files load() has read, in order: a renderer that trips on one names the last


def load(results: Path, name: str) -> dict:
    """results/NAME as a JSON object; ResultsError (one line naming the file) when it is missing, not JSON, or
    not an object."""
    path = results / name
    READ.append(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ResultsError(f"{path} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ResultsError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise ResultsError(f"{path} is not a JSON object (a results file starts with its run record)")
    return data


# ---- number formats (one place, so a table keeps its look when its numbers change) ----

def sci(x: float, digits: int = 1) -> str:
    """3.3e-6 style: no exponent padding, no plus sign."""
    mantissa, exponent = f"{x:.{digits}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def rate(x: float) -> str:
    """Images per second: three significant figures, at most two decimals (27.8, 4.21, 0.06)."""
    return f"{x:.0f}" if x >= 100 else f"{x:.1f}" if x >= 10 else f"{x:.2f}"


def span(lo: float, hi: float, fmt: str) -> str:
    a, b = format(lo, fmt), format(hi, fmt)
    return a if a == b else f"{a}-{b}"


def paper_number(x) -> str:
    return x if isinstance(x, str) else f"{x:g}"


def describe(machine: dict) -> str:
    """'2-vCPU Intel Xeon (AVX512-BF16, AMX), 24 GB, no GPU[, note]' from a run record's machine."""
    cpu = re.sub(r"\((R|TM)\)", "", machine.get("cpu_model") or "unknown CPU")
    cpu = re.sub(r"\s+(Processor|CPU)$", "", " ".join(cpu.split()))
    isa = [ISA_NAMES[f] for f in ISA_NAMES if f in (machine.get("isa") or [])]
    parts = [f"{machine.get('cpus')}-vCPU {cpu}" + (f" ({', '.join(isa)})" if isa else "")]
    if machine.get("ram_gb") is not None:
        parts.append(f"{machine['ram_gb']:.0f} GB")
    parts.append(", ".join(machine.get("gpus") or []) or "no GPU")
    if machine.get("note"):
        parts.append(machine["note"])
    return ", ".join(parts)


def origin(records: dict[str, dict]) -> str:
    """'From `results/a.json` and `results/b.json` (commit 128b752; transcribed ...).' for {file: record}."""
    groups: dict[str, list[str]] = {}
    for name, rec in records.items():
        commit = (rec.get("commit") or "unknown commit")[:7]
        how = ("transcribed from the README of that commit, raw output not kept" if rec.get("provenance")
               else f"{rec.get('date', '')[:10]}" + (", uncommitted changes" if rec.get("dirty") else ""))
        groups.setdefault(f"commit {commit}; {how}", []).append(f"`results/{name}`")
    clauses = []
    for what, files in groups.items():
        folders = {f.rsplit("/", 1)[0] for f in files}
        if len(files) > 2 and len(folders) == 1 and folders != {"`results"}:  # a folder of runs: name the folder
            files = [f"{folders.pop()}/`"]
        named = files[0] if len(files) == 1 else f"{', '.join(files[:-1])} and {files[-1]}"
        clauses.append(f"{named} ({what})")
    return f"From {'; '.join(clauses)}."
