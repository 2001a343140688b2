"""Write an output all at once, and only where writing it cannot destroy anything that is not ours.

`atomic_directory` builds a directory under a temporary sibling and renames it into place; `atomic_file` does
the same for one file. An existing output is either left untouched or replaced whole; a reader never sees a
half-written one. `write_whole` is the plain file writer for a directory the caller already holds (a locked run
directory): no overwrite rule, and the temporary keeps the suffix (cv2 picks the image format from it).

The overwrite rule (`check_output`, used by every writer and by the CLIs before their work starts):
- an output is never an input of the same command, never contains one and never lies inside one (compared
  after resolving symbolic links, so `--in link --out target` is caught too);
- never the current directory or a parent of it (replacing it would pull the floor from under the user);
- an existing output is replaced only with `overwrite`, never through a symbolic link, and only when its
  `owner` says it is ours: an empty directory, or one carrying our record and nothing else (see
  `directory_owner`). Everything else is refused with one line naming the path and the reason.

Leftovers of killed writes (`.NAME.<pid>.<8 chars>.tmp` and `.NAME.old-<pid>`) are removed by the next write
to the same place (`clean_leftovers`), but only when no live writer can own them: the pid in the name is not a
live process on this machine AND no process holds the flock every writer keeps on its temporary directory (a
lock dies with its process, SIGKILL included, so it also covers a writer on another machine sharing the disk,
where the pid test means nothing). Names from before the pid was part of them (`.NAME.<8 chars>.tmp`) carry no
pid and were never locked, so they are removed only once a day old.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

try:
    import fcntl
except ImportError:  # not POSIX: no locks, and no cleanup (see clean_leftovers)
    fcntl = None

LEGACY_LEFTOVER_AGE_S = 24 * 3600  # pid-less leftovers of the previous naming: removed once this old

# An owner looks at an existing output and says why it must not be replaced, or None when it is ours.
Owner = Callable[[Path], "str | None"]
Inputs = Sequence[tuple[str, "os.PathLike | str"]]  # (flag, path) of every input of the command


class OutputRefused(ValueError):
    """An output this command will not write or replace; the message is one line naming the path and why."""


def empty_directory_only(path: Path) -> str | None:
    """The owner that claims nothing: only an empty directory may be replaced."""
    if not path.is_dir():
        return "is a file, not a directory"
    return None if not any(path.iterdir()) else "is a directory that is not empty"


def directory_owner(what: str, record_file: str, is_ours: Callable[[dict], bool], entries: Iterable[str]) -> Owner:
    """An owner for directories a writer of ours leaves: `what` names them ("vitjax backbone"), `record_file` is
    the JSON record inside, `is_ours(record)` recognises it and `entries` are every top-level name the writer
    leaves. A directory with anything else in it also holds foreign files, which a replacement would delete."""
    entries = frozenset(entries)

    def owner(path: Path) -> str | None:
        if not path.is_dir():
            return f"is a file, not a {what} directory"
        names = sorted(p.name for p in path.iterdir())
        if not names:
            return None  # an empty directory holds nothing to lose
        try:
            record = json.loads((path / record_file).read_text())
        except (OSError, ValueError):  # missing, unreadable, not JSON, not UTF-8
            record = None
        if not isinstance(record, dict) or not is_ours(record):
            return f"is not a {what} directory (no {record_file} of one)"
        stray = [n for n in names if n not in entries]
        if stray:
            more = f" and {len(stray) - 3} more" if len(stray) > 3 else ""
            return f"holds files a {what} directory does not have ({', '.join(stray[:3])}{more})"
        return None

    return owner


def _real(path) -> Path:
    return Path(os.path.realpath(path))


def check_output(out, *, overwrite: bool, owner: Owner | None = None, inputs: Inputs = (),
                 flag: str | None = None) -> Path:
    """The absolute `out` when writing it is allowed by the overwrite rule (module docstring); OutputRefused
    otherwise. `flag` ("--out") prefixes the path in messages. Reads only: nothing is created or removed."""
    out = Path(out)
    name = f"{flag} {out}" if flag else str(out)
    real = _real(out)
    cwd = _real(os.getcwd())
    if real == cwd or real in cwd.parents:
        raise OutputRefused(f"{name} is the current directory or a parent of it; refusing to replace it")
    for in_flag, in_path in inputs:
        inp = _real(in_path)
        if real == inp:
            raise OutputRefused(f"{name} is the input {in_flag} {in_path}; refusing to write over an input")
        if real in inp.parents:
            raise OutputRefused(f"{name} contains the input {in_flag} {in_path}; refusing to replace it")
        if inp in real.parents:
            raise OutputRefused(f"{name} lies inside the input {in_flag} {in_path}; write it elsewhere")
    if not os.path.lexists(out):
        return Path(os.path.abspath(out))  # abspath, not absolute(): "a/b/.." must not be named ".."
    if not overwrite:
        raise OutputRefused(f"{name} already exists; pass --overwrite to replace it")
    if out.is_symlink():
        raise OutputRefused(f"{name} is a symbolic link; name the real path to replace it")
    reason = (owner or empty_directory_only)(out)
    if reason:
        raise OutputRefused(f"{name} {reason}; refusing to replace it")
    return Path(os.path.abspath(out))


# ---------------------------------------------------------------- leftovers and locks


def _pid_alive(pid: int) -> bool:
    if pid <= 0:  # 0 and negatives address process groups in kill(): never a writer's pid
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except (OverflowError, OSError):
        return False
    return True


_HELD = "held"


def _lock(path: Path):
    """An fd holding an exclusive flock on `path`; _HELD when another holder has it; None when this
    filesystem cannot lock (then only the pid speaks for a writer)."""
    if fcntl is None:
        return None
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        return _HELD if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES) else None
    return fd


def _unlock(fd) -> None:
    if isinstance(fd, int):
        os.close(fd)


def _leftover_patterns(name: str):
    n = re.escape(name)
    with_pid = [re.compile(rf"\.{n}\.(\d+)\.[a-z0-9_]{{8}}\.tmp"),  # a temporary directory or file (mkdtemp)
                re.compile(rf"\.{n}\.old-(\d+)"),  # a replaced directory, renamed aside before its removal
                re.compile(rf"\.{n}\.tmp-(\d+)")]  # convert.random_dino's temporary file before atomic_file
    legacy = re.compile(rf"\.{n}\.[a-z0-9_]{{8}}\.tmp")  # atomic_directory's name before the pid was in it
    return with_pid, legacy


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            path.unlink()


def clean_leftovers(out) -> list[Path]:
    """Remove the leftovers of killed writes to `out` (module docstring); returns what was removed. Only
    names that match our patterns exactly, only real directories and files (never a symbolic link), only when
    no live writer can own them."""
    out = Path(out).absolute()
    if os.name != "posix":  # os.kill(pid, 0) is not a liveness test elsewhere
        return []
    with_pid, legacy = _leftover_patterns(out.name)
    try:
        entries = list(os.scandir(out.parent))
    except OSError:
        return []
    removed = []
    for entry in entries:
        match = next((m for p in with_pid if (m := p.fullmatch(entry.name))), None)
        try:
            if entry.is_symlink() or not (entry.is_dir() or entry.is_file()):
                continue
            if match:
                if _pid_alive(int(match.group(1))):
                    continue
            elif legacy.fullmatch(entry.name):
                if time.time() - entry.stat().st_mtime < LEGACY_LEFTOVER_AGE_S:
                    continue
            else:
                continue
        except OSError:
            continue
        path = Path(entry.path)
        fd = _lock(path)
        if fd == _HELD:  # a writer is alive somewhere (another machine, or a reused pid of ours)
            continue
        try:
            _remove(path)
        finally:
            _unlock(fd)
        removed.append(path)
    return removed


def _normal_permissions(path: Path, mode: int) -> None:
    umask = os.umask(0)
    os.umask(umask)
    path.chmod(mode & ~umask)  # mkdtemp/mkstemp make 0700/0600; the output gets what a plain write would


# ---------------------------------------------------------------- writers


@contextlib.contextmanager
def atomic_directory(out_dir, *, overwrite: bool = False, owner: Owner | None = None, inputs: Inputs = (),
                     flag: str | None = None):
    """Yields a temporary directory; on normal exit it becomes `out_dir`, on an exception it is removed.

    `check_output` is applied before the work and again just before the rename (a long write gives others
    time to put something there); `owner` says which existing directories may be replaced (default: only an
    empty one)."""
    out = check_output(out_dir, overwrite=overwrite, owner=owner, inputs=inputs, flag=flag)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_leftovers(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", suffix=".tmp", dir=out.parent))
    tmp_lock = _lock(tmp)  # held until we are done: tells clean_leftovers of other writers we are alive
    old, old_lock = None, None
    try:
        _normal_permissions(tmp, 0o777)
        yield tmp
        check_output(out, overwrite=overwrite, owner=owner, inputs=inputs, flag=flag)
        if os.path.lexists(out):
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            if os.path.lexists(old):  # a leftover under our own pid: an earlier process that had it, now dead
                held = _lock(old)
                if held == _HELD:
                    raise OutputRefused(f"{out} is being replaced by another write of this process")
                _unlock(held)
                _remove(old)
            old_lock = _lock(out)
            out.rename(old)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not os.path.lexists(out):
            old.rename(out)  # put the previous directory back
        raise
    else:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)  # still locked: a cleaner elsewhere leaves it to us
    finally:
        _unlock(tmp_lock)
        _unlock(old_lock)


@contextlib.contextmanager
def atomic_file(out_file, *, overwrite: bool = False, owner: Owner | None = None, inputs: Inputs = (),
                flag: str | None = None):
    """Yields a temporary path beside `out_file` (an empty file) to write; on normal exit it replaces
    `out_file` in one rename, on an exception it is removed. `owner` must accept the existing file to replace
    it (there is no default owner for files: without one, an existing file is never replaced)."""
    refuse_all: Owner = lambda p: "exists and no owner of it was named"  # noqa: E731
    owner = owner or refuse_all
    out = check_output(out_file, overwrite=overwrite, owner=owner, inputs=inputs, flag=flag)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_leftovers(out)
    fd, name = tempfile.mkstemp(prefix=f".{out.name}.{os.getpid()}.", suffix=".tmp", dir=out.parent)
    tmp = Path(name)
    try:
        if fcntl is not None:  # held until we are done, as for atomic_directory; a failure only loses that
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        _normal_permissions(tmp, 0o666)
        yield tmp
        check_output(out, overwrite=overwrite, owner=owner, inputs=inputs, flag=flag)
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    finally:
        os.close(fd)


def write_whole(path: Path, write) -> None:
    """write(tmp) then rename over `path`: a failed write (a full disk) keeps the previous file, never half of one.
    The temporary name keeps the suffix, from which cv2 picks the image format."""
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(tmp)
        if not tmp.is_file():  # cv2.imwrite reports a failed write only by returning False
            raise OSError(f"cannot write {path} (is the disk full?)")
        os.replace(tmp, path)
    except OSError as e:
        raise OSError(e.errno, e.strerror, str(path)) if e.strerror else e
    finally:
        tmp.unlink(missing_ok=True)
