"""One process per run directory: an exclusive `flock` on RUN/.lock, held from before any check until exit.

    with run_lock.hold(run_dir, create=True) as lock:   # RunInUse if a live process holds it
        ...                                             # the whole run

Why flock: the kernel drops the lock when the holder's last descriptor closes, which happens on every exit,
SIGKILL and crashes included, so a dead holder never leaves a stale lock (the RUN/.lock file may stay behind;
it is empty and is not a lock by itself). flock locks the inode, so a copy (`cp -r`) gets its own lock and a
move (`mv`) keeps it. Nothing is written into the file: a refused process changes nothing in the directory, and
the holder's pid comes from the kernel's table (/proc/locks, Linux; "pid unknown" elsewhere).

A lock file this process created is removed when it lets go, so a run refused before it wrote anything leaves
no trace; directories created for it are removed too while empty. Removing a lock file that others may have
opened is safe because `hold` re-checks, once it has the lock, that the path still names the inode it locked.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import os
from pathlib import Path

LOCK_NAME = ".lock"


class RunInUse(RuntimeError):
    """Another live process holds the run directory; the message is one line."""


@dataclasses.dataclass
class Lock:
    path: Path
    fd: int
    created: bool  # this process made the lock file (and `made_dirs`): it removes them when done
    made_dirs: list


def holder_pid(fd: int) -> int | None:
    """The pid holding a flock on the file open as `fd`, from /proc/locks (Linux); None if it cannot be told."""
    st = os.fstat(fd)
    ident = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        table = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return None
    for line in table:
        # "1: FLOCK  ADVISORY  WRITE 21246 fe:00:2147374 0 EOF"; "->" marks a waiter, not a holder
        fields = line.split()
        if len(fields) >= 6 and fields[1] == "FLOCK" and "->" not in line and fields[5] == ident:
            return int(fields[4])
    return None


def _mkdirs(directory: Path) -> list:
    """mkdir -p that returns the directories it made, deepest last."""
    missing = []
    d = directory
    while not d.exists():
        missing.append(d)
        d = d.parent
    made = []
    for d in reversed(missing):
        try:
            d.mkdir()
            made.append(d)
        except FileExistsError:
            pass  # another process made it meanwhile; it is not ours to remove
    return made


def acquire(run_dir, *, create: bool, command: str = "train.run") -> Lock:
    """Take RUN/.lock. create: make RUN (and parents) if missing, else FileNotFoundError. RunInUse if held
    (`command` names the kind of run in the message)."""
    run_dir = Path(run_dir)
    path = run_dir / LOCK_NAME
    made_dirs = []
    while True:
        if create:
            made_dirs += _mkdirs(run_dir)
        if not run_dir.is_dir():
            raise (NotADirectoryError if run_dir.exists() else FileNotFoundError)(f"{run_dir} is not a directory")
        created = False
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
            created = True
        except FileExistsError:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
            except FileNotFoundError:
                continue  # its holder removed it between our two opens: start over
        except FileNotFoundError:
            continue  # the directory went away (a refused run removes what it made) after our check: start over
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = holder_pid(fd)
            os.close(fd)
            raise RunInUse(f"{run_dir} is in use by another {command} "
                           f"(pid {pid if pid is not None else 'unknown'}); wait for it to end or stop it") from None
        except BaseException:
            os.close(fd)
            raise
        # The file may have been removed (and maybe recreated) by its previous holder after we opened it: a lock on
        # an unlinked inode excludes nobody, so only keep it while the path still names the inode we locked.
        mine = os.fstat(fd)
        try:
            now = os.stat(path)
        except FileNotFoundError:
            now = None
        if now is not None and (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
            return Lock(path, fd, created, made_dirs)
        os.close(fd)


def release(lock: Lock) -> None:
    """Let go; what this process created (the lock file, then empty directories) is removed first, still locked."""
    try:
        if lock.created:
            with contextlib.suppress(FileNotFoundError):
                lock.path.unlink()
            for d in reversed(lock.made_dirs):
                with contextlib.suppress(OSError):
                    d.rmdir()  # only while empty: a run that wrote anything keeps its directory
    finally:
        os.close(lock.fd)  # closing the only descriptor drops the flock


@contextlib.contextmanager
def hold(run_dir, *, create: bool, command: str = "train.run"):
    lock = acquire(run_dir, create=create, command=command)
    try:
        yield lock
    finally:
        release(lock)
