"""A CLI's --json results file: checked before the work, written whole after it, replaced only when ours.

A results JSON is run_record.write's (the run record, then the CLI's data). An existing one is replaced only when
its "command" says the same `python -m MODULE` wrote it (`result_owner`; a module's former name counts, so a
committed result can be re-measured after a move); the overwrite rule is vitjax/atomic_dir.py's. Every CLI with a
--json output checks it with `check_json` before its work and writes it with `write_json` after.
"""

from __future__ import annotations

import json
from pathlib import Path

from cli import run_record
from cli.output_path import check_writable
from vitjax.atomic_dir import atomic_file, check_output


# module -> the names it had when results still in results/ were written (the rooms of nav/ and train/)
FORMER_NAMES = {"nav.bench.profile_step": ("nav.profile_step",), "nav.bench.robot_latency": ("nav.robot_latency",),
                "train.pretrain.ssl_compare": ("train.ssl_compare",), "train.pretrain.knn_probe": ("train.knn_probe",)}


def result_owner(module: str):
    """An atomic_file owner: an existing JSON may be replaced only when `python -m module` wrote it."""
    names = (module, *FORMER_NAMES.get(module, ()))

    def owner(path: Path) -> str | None:
        try:
            command = json.loads(path.read_text()).get("command", "")
        except (OSError, ValueError, AttributeError):
            command = None
        if isinstance(command, str) and any((command + " ").startswith(f"python -m {n} ") for n in names):
            return None
        return f"is not a result written by python -m {module}"
    return owner


def check_json(path, module: str, inputs) -> Path:
    """--json is writable and, if it exists, ours to replace (nothing is created): before the work starts."""
    check_writable(path, "--json")
    return check_output(path, overwrite=True, owner=result_owner(module), inputs=inputs, flag="--json")


def json_error(path, module: str, inputs=()) -> str | None:
    """check_json's refusal as one line, or None when --json may be written (a CLI's list of input errors)."""
    try:
        check_json(path, module, inputs)
    except ValueError as e:
        return str(e)
    return None


def write_json(path, report: dict, module: str, argv, inputs=(), indent: int = 2) -> dict:
    """run_record.write's JSON, through a temporary sibling renamed over `path` (a reader never sees half);
    returns what was written."""
    with atomic_file(path, overwrite=True, owner=result_owner(module), inputs=inputs, flag="--json") as tmp:
        return run_record.write(tmp, report, module, argv, indent=indent)
