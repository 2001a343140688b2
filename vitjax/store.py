"""The one checkpoint store: a directory holding an orbax checkpoint of a param tree and a strict JSON record.

    DIR/params/          orbax (v1) pytree checkpoint of the nested param dict (float32 numpy arrays)
    DIR/<record file>    {"format": ..., "format_version": ..., <what the format's owner writes>}

Two formats use it: a converted backbone (`vitjax.vit.save` / `vit.load`: DIR/meta.json) and a trained
segmenter (`vitjax.segmenter.save` / `vitjax.load`: RUN/model/model.json). Reading is strict (the record's
format and version, every expected key with its exact shape, nothing extra) and every failure is one
`CheckpointFormatError` with a one-line message. Writing is atomic: a temporary sibling directory renamed into
place, so an existing DIR is either left untouched or replaced whole; it is replaced only when it is empty or
holds exactly a checkpoint of the same format (vitjax/atomic_dir.py's overwrite rule), else `OutputRefused`.
A failed orbax operation's leftover reports (tracebacks printed later, up to interpreter exit) are dropped
process-wide before orbax first runs (`quiet_orbax_leftovers`), so the one-line error stays the only line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vitjax import atomic_dir, param_tree
from vitjax.atomic_dir import atomic_directory


class CheckpointFormatError(ValueError):
    """A checkpoint directory or param tree that cannot be used; the message is one line."""


class OutputRefused(CheckpointFormatError, atomic_dir.OutputRefused):
    """An existing directory `save` will not replace (foreign files, the working directory, ...). Both a
    CheckpointFormatError (what callers of the store already catch) and an atomic_dir.OutputRefused."""


@dataclasses.dataclass(frozen=True)
class Format:
    name: str  # the record's "format"
    version: int  # the record's "format_version" this code reads and writes
    record_file: str
    missing: str  # the message when the record file is absent; {path} is the directory


BACKBONE = Format("vitjax.backbone", 1, "meta.json", "{path} is not a vitjax backbone directory: meta.json is missing")
SEGMENTER = Format("vitjax.segmenter", 1, "model.json",
                   "{path} holds no trained model (no model.json; has training finished?)")


_ORBAX = f"{os.sep}orbax{os.sep}"


def _is_orbax_leftover(unraisable) -> bool:
    """A report of a failed orbax operation's leftovers: a callback into its closed event loop, or one of its
    coroutines garbage-collected with the failure it already raised to us."""
    if isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == "Event loop is closed":
        return True
    code = getattr(unraisable.object, "cr_code", None)
    return code is not None and _ORBAX in code.co_filename


# how tensorstore spells a failure (an absl status code first): "DATA_LOSS: Error opening "zarr3" driver: ..."
_TENSORSTORE_STATUS = re.compile(r"(CANCELLED|UNKNOWN|INVALID_ARGUMENT|DEADLINE_EXCEEDED|NOT_FOUND|ALREADY_EXISTS|"
                                 r"PERMISSION_DENIED|RESOURCE_EXHAUSTED|FAILED_PRECONDITION|ABORTED|OUT_OF_RANGE|"
                                 r"UNIMPLEMENTED|INTERNAL|UNAVAILABLE|DATA_LOSS|UNAUTHENTICATED): ")


def _not_an_orbax_task_report(record: logging.LogRecord) -> bool:
    """asyncio logs "Task exception was never retrieved" for each of a failed orbax read's parallel tasks when the
    task is collected (during the load, or at exit); the failure itself was raised to us. Such a task is an
    orbax coroutine, or a bare wrapper of a tensorstore future (`_wrap_awaitable`, no orbax frame in sight)
    holding tensorstore's status error."""
    text = record.getMessage()
    if "exception was never retrieved" not in text:
        return True
    error = record.exc_info[1] if record.exc_info else None
    return not (_ORBAX in text or (error is not None and _TENSORSTORE_STATUS.match(str(error))))


def quiet_orbax_leftovers() -> None:
    """Process-wide, once: drop the reports tensorstore and asyncio print after an orbax operation failed.

    When a load (a damaged data file) or a save fails, orbax closes its event loop while tensorstore still has
    callbacks queued for it; each then fails and is reported through sys.unraisablehook as a bare "Event loop
    is closed" traceback, often at interpreter exit; its coroutines and tasks that held the failure are reported
    again when collected. All of that comes after the real error was raised (and reported by the CLI on one
    line). Every other report passes. The one definition: train/checkpoints.py (the training checkpoints) uses
    it too."""
    asyncio_log = logging.getLogger("asyncio")
    if _not_an_orbax_task_report not in asyncio_log.filters:
        asyncio_log.addFilter(_not_an_orbax_task_report)
    previous = sys.unraisablehook
    if getattr(previous, "_drops_orbax_leftovers", False):
        return

    def hook(unraisable):
        if not _is_orbax_leftover(unraisable):
            previous(unraisable)

    hook._drops_orbax_leftovers = True
    sys.unraisablehook = hook
    # a failed restore leaves orbax's per-array device_put coroutine unstarted; collected at exit, Python warns
    warnings.filterwarnings("ignore", message=r"coroutine '.*_index_and_device_put' was never awaited",
                            category=RuntimeWarning)


def check_shapes(params, expected: dict, what: str) -> None:
    """Raise unless `params` has exactly the flat {name: shape} `expected`; `what` names the expectation."""
    found = param_tree.shapes(params) if isinstance(params, dict) else {}
    report = param_tree.mismatch_report(found, expected)
    if report:
        raise CheckpointFormatError(f"{what}: {report}")


def owner(fmt: Format) -> atomic_dir.Owner:
    """Which existing directories a save of `fmt` may replace: empty, or its record (any version) + params/."""
    return atomic_dir.directory_owner(fmt.name.replace(".", " "), fmt.record_file,
                                      lambda record: record.get("format") == fmt.name, ("params", fmt.record_file))


@contextlib.contextmanager
def this_process_alone():
    """orbax's context for a file one process writes or reads by itself: with several JAX processes
    (jax.distributed), orbax would otherwise wait for all of them at its barriers. orbax 0.12's save also checks
    that every process names the same directory with a collective over all processes, whatever the active ones:
    that check is skipped here, where only this process takes part."""
    import orbax.checkpoint as ocp

    me = jax.process_index()
    context = ocp.v1.Context()
    context.multiprocessing.primary_host, context.multiprocessing.active_processes = me, {me}
    if jax.process_count() == 1:
        with context:
            yield
        return
    from orbax.checkpoint.experimental.v1._src.saving import execution
    check = execution._check_directory_consistency
    execution._check_directory_consistency = lambda directory: None
    try:
        with context:
            yield
    finally:
        execution._check_directory_consistency = check


def save(out_dir, params, fmt: Format, record: dict, *, overwrite: bool = False) -> Path:
    """Write `params` and the record (format fields added) to `out_dir` atomically; returns the directory."""
    import orbax.checkpoint as ocp

    quiet_orbax_leftovers()
    host = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
    record = {"format": fmt.name, "format_version": fmt.version, **record}
    try:
        with atomic_directory(out_dir, overwrite=overwrite, owner=owner(fmt)) as tmp:
            with this_process_alone():
                ocp.v1.save(tmp / "params", host)
            (tmp / fmt.record_file).write_text(json.dumps(record, indent=2) + "\n")
    except atomic_dir.OutputRefused as e:
        raise OutputRefused(str(e)) from None
    return Path(out_dir).absolute()


def read_record(directory, fmt: Format) -> dict:
    """The parsed record of `directory`; CheckpointFormatError if missing, not JSON, or another format/version."""
    directory = Path(directory)
    path = directory / fmt.record_file
    if not path.is_file():
        raise CheckpointFormatError(fmt.missing.format(path=directory))
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointFormatError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(record, dict) or record.get("format") != fmt.name:
        raise CheckpointFormatError(f"{path} is not a {fmt.name} file")
    if record.get("format_version") != fmt.version:
        raise CheckpointFormatError(
            f"{path}: unsupported format_version {record.get('format_version')!r} (this is v{fmt.version})")
    return record


ORBAX_METADATA = "_CHECKPOINT_METADATA"  # orbax's JSON bookkeeping beside the data


def orbax_metadata_problem(checkpoint_dir) -> str | None:
    """Why the _CHECKPOINT_METADATA of an orbax checkpoint directory is unusable (None: absent or a JSON object).
    Checked before orbax reads it: orbax logs an absl ERROR that prints the file's contents, then goes on without
    it (and a training checkpoint's metrics with it)."""
    path = Path(checkpoint_dir) / ORBAX_METADATA
    if not path.is_file():
        return None
    try:
        if isinstance(json.loads(path.read_bytes()), dict):
            return None
    except (json.JSONDecodeError, UnicodeDecodeError):
        pass
    return f"{ORBAX_METADATA} is damaged (not a JSON object)"


def is_orbax_metadata_report(record: logging.LogRecord) -> bool:
    """orbax's absl ERROR for a _CHECKPOINT_METADATA that does not parse (it dumps the file's contents); the
    readers here report that file in their own line (orbax_metadata_problem)."""
    return record.getMessage().startswith("Failed to json parse Metadata file")


def load_params(directory, fmt: Format, expected: dict):
    """The param tree of `directory` as float32 jax arrays, checked against the flat {name: shape} `expected`."""
    import orbax.checkpoint as ocp

    directory = Path(directory)
    if not (directory / "params").is_dir():
        raise CheckpointFormatError(f"{directory} has no params/ checkpoint")
    if problem := orbax_metadata_problem(directory / "params"):
        raise CheckpointFormatError(f"cannot read {directory / 'params'}: {problem}")
    quiet_orbax_leftovers()  # a damaged data file: the error below is the only line, also at exit
    try:
        with this_process_alone():
            params = ocp.v1.load((directory / "params").absolute())  # orbax wants absolute paths; numpy leaves
    except Exception as e:  # orbax raises many types for a damaged checkpoint; report it on one line
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointFormatError(f"cannot read {directory / 'params'}: {first}") from None
    check_shapes(params, expected, f"{directory / 'params'} does not match {fmt.record_file}")
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
