"""Write a directory all at once: build it under a temporary sibling, then rename it into place.

An existing directory is either left untouched (the write failed, or overwrite was not asked for) or replaced
whole; a reader never sees a half-written one.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_directory(out_dir, *, overwrite: bool = False):
    """Yields a temporary directory; on normal exit it becomes `out_dir`, on an exception it is removed."""
    out = Path(out_dir).absolute()
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (pass overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp makes it 0700; give the final directory normal permissions
    old = None
    try:
        yield tmp
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            out.rename(old)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not out.exists():
            old.rename(out)  # put the previous directory back
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
