"""Several processes of one run on this machine, over loopback: what tests/test_multiprocess.py and
train/bench_processes.py launch (each process gets `devices` simulated CPU devices and the flags of
train/distributed.py for a coordinator on 127.0.0.1).

    procs = launch("train.pretrain", [...], processes=2, devices=2)
    [(returncode, stdout, stderr), ...] = finish(procs)
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEVICE_FLAG = "--xla_force_host_platform_device_count"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def environment(devices: int, base: dict | None = None) -> dict:
    """`base` (default os.environ) on the CPU with `devices` simulated devices (XLA_FLAGS' other flags kept)."""
    base = dict(os.environ if base is None else base)
    flags = [f for f in base.get("XLA_FLAGS", "").split() if not f.startswith(DEVICE_FLAG)]
    return base | {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": " ".join(flags + [f"{DEVICE_FLAG}={devices}"])}


def launch(module: str, args, processes: int, devices: int, extra=lambda i: (), env: dict | None = None) -> list:
    """`python -m module args` as `processes` processes of one run (Popen objects, stdout and stderr piped);
    extra(i): more arguments for process i."""
    cluster = [] if processes == 1 else ["--coordinator", f"127.0.0.1:{free_port()}", "--num-processes",
                                         str(processes)]
    return [subprocess.Popen([sys.executable, "-m", module, *map(str, args), *cluster,
                              *(["--process-id", str(i)] if processes > 1 else []), *map(str, extra(i))],
                             cwd=ROOT, env=environment(devices, env), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
            for i in range(processes)]


def finish(procs, timeout: float = 600) -> list:
    """[(returncode, stdout, stderr)] of every process, once all have ended."""
    outputs = [p.communicate(timeout=timeout) for p in procs]
    return [(p.returncode, *o) for p, o in zip(procs, outputs)]
