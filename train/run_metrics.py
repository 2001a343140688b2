"""RUN/metrics.jsonl: one JSON record per finished epoch, appended before that epoch's checkpoint is saved.

Reading it back (--resume) is strict except for the one damage a crash can cause: records are appended with a
single write ending in a newline, so a write cut short (SIGKILL, power loss) leaves a last line without its
newline. Such a torn last line that is not a complete record is dropped, with a warning (`warnings`, printed by
the caller once it goes ahead). Any other line that is not a JSON object with "phase" and "epoch" is refused
with `MetricsError`, naming the file and line. Writes never leave a half record behind: a failed append (a full
disk) is cut back to the previous length, and a rewrite goes to a temporary sibling that replaces the file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from vitjax.atomic_dir import write_whole


class MetricsError(ValueError):
    """A metrics.jsonl that cannot be read back; the message is one line."""


def _record(raw: bytes):
    """The record in one line, or None if it is not a JSON object with a str "phase" and an int "epoch"."""
    try:
        record = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    ok = isinstance(record, dict) and isinstance(record.get("phase"), str) and \
        isinstance(record.get("epoch"), int) and not isinstance(record.get("epoch"), bool)
    return record if ok else None


class Metrics:
    def __init__(self, path: Path, write: bool = True):
        """write False: records are kept in memory only (the processes of a multi-process run but process 0)."""
        self.path, self.write = Path(path), write
        self.records, self.warnings, self._dirty = [], [], False
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return
        except OSError as e:
            raise MetricsError(f"cannot read {self.path}: {e.strerror or e}") from None
        lines = data.split(b"\n")
        torn = lines.pop()  # b"" when the file ends with its newline, as every complete write does
        for number, raw in enumerate(lines, 1):
            record = _record(raw)
            if record is None:
                raise MetricsError(f"{self.path} line {number} is not a metrics record (a JSON object with phase "
                                   "and epoch); damaged or edited?")
            self.records.append(record)
        if torn:
            record = _record(torn)
            if record is None:
                self.warnings.append(f"{self.path} line {len(lines) + 1} is a torn record (the write was cut "
                                     "short); dropped it")
            else:
                self.records.append(record)  # complete but for its newline: keep it
            self._dirty = True  # rewrite it whole, ending in a newline

    def keep_until(self, done: dict) -> None:
        """On resume: drop records of epochs whose checkpoint was never written (killed between the two) or was
        set aside as damaged; rewrites the file only if that changes it."""
        kept = [r for r in self.records if r["epoch"] <= done.get(r["phase"], 0)]
        if kept == self.records and not self._dirty:
            return
        self.records = kept
        if not self.write:
            return
        text = "".join(json.dumps(r) + "\n" for r in self.records)

        def synced(tmp: Path) -> None:  # on the disk before it replaces the file
            with open(tmp, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())

        write_whole(self.path, synced)  # an OSError names the file, not its temporary
        self._dirty = False

    def append(self, record: dict) -> None:
        if not self.write:
            self.records.append(record)
            return
        line = (json.dumps(record) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            size = os.fstat(fd).st_size
            try:
                written = 0
                while written < len(line):
                    written += os.write(fd, line[written:])
                os.fsync(fd)
            except OSError as e:
                # a full disk may have taken part of the line: cut it back so the file stays whole records
                os.ftruncate(fd, size)
                raise OSError(e.errno, e.strerror, str(self.path)) from None
        finally:
            os.close(fd)
        self.records.append(record)
