"""One line, not an abort's page, when another process of a multi-process run dies.

    return peer_watch.watch("train.run", argv)   # in main(), when train/distributed.py's flags ask for processes

JAX's coordination service aborts every surviving process once one stops sending heartbeats (after
--coordinator-timeout seconds): absl's fatal log, a "Check failure stack trace" and SIGABRT, from C++, where
Python cannot catch it. So the command runs itself once more as a child (same interpreter, same arguments, with
distributed.SUPERVISED_ENV set) and passes its stdout and stderr through line by line, holding back only the
coordination service's own log lines, gloo's connection notes and the abort's stack trace (the lines that follow a
service error are held until the child ends: passed on unless the abort came, and only the child's own
`module: ...` lines when the child itself exits EXIT_PEER_LOST, as it does on a failed collective). A child that
ends in that abort becomes one line on stderr and exit code EXIT_PEER_LOST; any other exit status is the child's.
SIGINT and SIGTERM are passed on to the child.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

from cli.exit_codes import EXIT_PEER_LOST
from train.distributed import SUPERVISED_ENV

# absl/glog lines ("F1223 21:38:15.414996 3501 client.h:80] ...") of the distributed runtime's own files
SERVICE_LOG = re.compile(r"^[IWEF]\d{4} [\d:.]+\s+\d+ (coordination_service\w*|client|distributed\w*|"
                         r"preemption\w*|grpc\w*)\.(cc|h):\d+\]")
RUNTIME_ERROR = re.compile(r"^[EF]\d{4} [\d:.]+\s+\d+ [\w.]+\.(cc|h):\d+\]")  # any C++ error line of the runtime
FATAL = re.compile(r"^F\d{4} .*Terminating process because the JAX distributed service detected fatal errors")
# gloo's connection notes on stdout; their C++ threads' writes can split one note over two lines
NOISE = re.compile(r"\[Gloo\] |connected peer ranks")


def watched() -> bool:
    """Is this process the watched child (or must it run as it is)?"""
    return os.environ.get(SUPERVISED_ENV) == "1"


def exit_with_watcher() -> None:
    """In the watched child: end when the watcher dies (SIGKILL included), never live on as an orphan."""
    if not watched():
        return
    parent = os.getppid()

    def poll():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(EXIT_PEER_LOST)

    threading.Thread(target=poll, daemon=True, name="watcher-alive").start()


def supervise(module: str, requested: bool, argv) -> int | None:
    """In a CLI's main(): when several processes are `requested` and this is not the watched child, run the
    command as one (watch) and give its exit status; else None, the command goes on here (a watched child ends
    when its watcher does)."""
    if requested and not watched():
        return watch(module, argv)  # a dead peer: one line, not an abort's page
    exit_with_watcher()
    return None


def _child_env() -> dict:
    return dict(os.environ, **{SUPERVISED_ENV: "1", "PYTHONUNBUFFERED": "1"})


def _reason(line: str) -> str:
    """The status of the fatal line ("UNAVAILABLE: The following tasks are unhealthy ..."), short."""
    status = line.split("absl::Status: ", 1)[-1].strip() if "absl::Status: " in line else ""
    return status[:200] or "another process stopped"


def _pass_stdout(stream) -> None:
    for line in stream:  # gloo prints its connection notes to stdout
        if not NOISE.search(line):
            sys.stdout.write(line)
            sys.stdout.flush()


def _pass_stderr(stream, module: str, child) -> str | None:
    """Pass the child's stderr on, holding what the runtime's errors bring; the abort's fatal line, or None."""
    fatal, trouble = None, None  # trouble: lines held since the service logged an error (its continuation lines)
    for line in stream:
        if FATAL.match(line):
            fatal = line  # what follows is the status's continuation and the stack trace
        if fatal is not None or NOISE.search(line):
            continue
        # held from an error of the runtime, or a warning of the service, on: the abort may follow, and the
        # message's continuation lines (gRPC's report) come with it
        if trouble is None and (RUNTIME_ERROR.match(line) or (SERVICE_LOG.match(line) and line[0] != "I")):
            trouble = []
        if SERVICE_LOG.match(line):
            continue
        if trouble is not None:
            trouble.append(line)
        else:
            sys.stderr.write(line)
    code = child.wait()
    if fatal is None and trouble:  # no abort came: the held lines were the child's ...
        if code == EXIT_PEER_LOST:  # ... but it found the lost peer itself: its one line, not the service's report
            trouble = [line for line in trouble if line.startswith(f"{module}: ")]
        sys.stderr.writelines(trouble)
    return fatal


def watch(module: str, argv) -> int:
    """Run `python -m module argv` as a watched child; its exit status, or EXIT_PEER_LOST after the abort."""
    argv = sys.argv[1:] if argv is None else list(argv)
    child = subprocess.Popen([sys.executable, "-m", module, *argv], env=_child_env(), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, errors="replace", bufsize=1)
    out = threading.Thread(target=_pass_stdout, args=(child.stdout,), daemon=True, name="stdout")
    out.start()
    saved = {sig: signal.signal(sig, lambda s, _frame: child.send_signal(s)) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        fatal = _pass_stderr(child.stderr, module, child)
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    out.join()
    code = child.returncode
    if fatal is None:
        return code if code >= 0 else 128 - code  # a signal: as a shell reports it
    print(f"{module}: error: the run's processes lost one of them (JAX distributed service: {_reason(fatal)}); "
          "see the other processes' logs", file=sys.stderr)
    return EXIT_PEER_LOST
