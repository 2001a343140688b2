"""Process helpers for the simulator server (SIMULATOR VENV; stdlib only): own Xvfb, parent watch."""
from __future__ import annotations

import ctypes
import os
import select
import signal
import subprocess
import time

PR_SET_PDEATHSIG = 1


def _die_with_parent():
    """preexec_fn for Xvfb: the kernel SIGTERMs it when this server process dies, even by SIGKILL."""
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def start_xvfb(timeout=15.0) -> subprocess.Popen:
    """Start Xvfb on a display it picks itself (-displayfd) and point DISPLAY at it."""
    r, w = os.pipe()
    proc = subprocess.Popen(
        ["Xvfb", "-displayfd", str(w), "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
        pass_fds=(w,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        preexec_fn=_die_with_parent)
    os.close(w)
    data, deadline = b"", time.time() + timeout
    while not data.endswith(b"\n"):
        ready, _, _ = select.select([r], [], [], max(0.0, deadline - time.time()))
        chunk = os.read(r, 64) if ready else b""
        if not chunk:
            proc.kill()
            raise RuntimeError("Xvfb did not report a display (is the xvfb package installed?)")
        data += chunk
    os.close(r)
    os.environ["DISPLAY"] = ":" + data.decode().strip()
    return proc


def watch_parent(ppid: int) -> None:
    """Exit at once if the client dies without closing our stdin (e.g. a forked child still holds it)."""
    while True:
        if os.getppid() != ppid:
            os._exit(3)
        time.sleep(0.2)
