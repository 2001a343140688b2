"""Several processes, one run: `jax.distributed` set up from flags or from the cluster's environment.

    --coordinator HOST:PORT --num-processes N --process-id I    every process of the run, I = 0 .. N-1
    --distributed                                               a TPU VM slice (--worker=all) or Open MPI: JAX
                                                                reads the cluster from its environment
    (nothing)                                                   SLURM with more than one task (srun): the same;
                                                                otherwise one process, as before

One process is unchanged: `initialize` does nothing and `process_count()` is 1. With several, every process runs
the same program on its own devices; the mesh of train/steps.py spans all of them (`jax.devices()`), each process
prepares only the rows of each global batch its devices hold, and process 0 alone writes the run's files
(config.json, metrics, plots, the exported model); orbax checkpoints are saved and restored by all of them
together, into one --out every host sees (a shared file system or a bucket).

A process that dies leaves the others in a collective that never completes: JAX's coordination service notices
the missing heartbeats after --coordinator-timeout seconds and aborts them (train/peer_watch.py turns that abort
into one line). On CPU the collectives are gloo's (jax_cpu_collectives_implementation), over TCP, loopback
included.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import sys
import zlib

import jax
import numpy as np

from cli.exit_codes import EXIT_PEER_LOST
from train import run_lock

COORDINATOR_TIMEOUT_S = 60  # default of --coordinator-timeout: joining, and a silent peer declared dead
SUPERVISED_ENV = "VITJAX_PEER_WATCHED"  # set by train/peer_watch.py in the process it watches


class DistributedError(RuntimeError):
    """The processes could not form a run (bad flags, an unreachable coordinator); the message is one line."""


def add_flags(parser: argparse.ArgumentParser) -> None:
    """The multi-process flags of train.run and train.pretrain (not settings: config.json does not record them, and
    a run may resume on another number of processes)."""
    g = parser.add_argument_group("several processes (train/distributed.py)")
    g.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="process 0's address, the same for every process of the run")
    g.add_argument("--num-processes", type=int, default=None, help="processes in the run (with --coordinator)")
    g.add_argument("--process-id", type=int, default=None, help="this process, 0 .. N-1 (with --coordinator)")
    g.add_argument("--distributed", action="store_true",
                   help="read the processes from the cluster's environment (TPU VM slice, SLURM, Open MPI)")
    g.add_argument("--coordinator-timeout", type=int, default=COORDINATOR_TIMEOUT_S, metavar="S",
                   help="seconds to wait for the others to join, and after which a silent process counts as dead")


def slurm_tasks() -> int:
    """The task count of this SLURM step (set by srun only: a batch script's own shell is one process), else 1."""
    try:
        return int(os.environ.get("SLURM_STEP_NUM_TASKS") or 1)
    except ValueError:
        return 1


def requested(args: argparse.Namespace) -> bool:
    """Does this command line (or SLURM) ask for several processes?"""
    return args.coordinator is not None or args.distributed or slurm_tasks() > 1


def check_flags(args: argparse.Namespace) -> None:
    explicit = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in explicit) and not all(v is not None for v in explicit):
        raise DistributedError("--coordinator, --num-processes and --process-id go together")
    if args.coordinator is not None:
        host, _, port = args.coordinator.rpartition(":")
        if not host or not port.isdigit():
            raise DistributedError(f"--coordinator {args.coordinator!r} is not HOST:PORT")
        if args.num_processes < 1 or not 0 <= args.process_id < args.num_processes:
            raise DistributedError(f"--process-id {args.process_id} must be in 0 .. --num-processes - 1 "
                                   f"({args.num_processes - 1})")
    if args.coordinator_timeout < 1:
        raise DistributedError(f"--coordinator-timeout must be >= 1, got {args.coordinator_timeout}")


def initialize(args: argparse.Namespace) -> None:
    """Join the run's processes (a no-op unless `requested`); DistributedError with one line if they cannot."""
    check_flags(args)
    if not requested(args):
        return
    if os.environ.get("JAX_PLATFORMS", "").split(",")[0] in ("", "cpu"):
        # CPU devices need a collectives backend across processes; accelerators bring their own (NCCL, ICI)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    explicit = {} if args.coordinator is None else {
        "coordinator_address": args.coordinator, "num_processes": args.num_processes, "process_id": args.process_id}
    timeout = args.coordinator_timeout
    try:
        jax.distributed.initialize(**explicit, initialization_timeout=timeout, heartbeat_timeout_seconds=timeout,
                                   shutdown_timeout_seconds=timeout)
    except Exception as e:  # jaxlib raises XlaRuntimeError / ValueError with multi-line texts
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise DistributedError(f"cannot join the run's processes: {first[:300]}") from None


def peer_lost(command: str, error: BaseException):
    """A collective failed because another process went away (gloo: "Connection reset by peer"): one line, exit
    EXIT_PEER_LOST at once. os._exit: a normal exit would wait at jax.distributed's shutdown barrier for the dead
    process, then abort with a page of its own."""
    first = (str(error).strip().splitlines() or [type(error).__name__])[0]
    print(f"{command}: error: the run's processes lost one of them ({first[:200]}); see the other processes' logs",
          file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(EXIT_PEER_LOST)


def process_count() -> int:
    return jax.process_count()


def is_main() -> bool:
    """Process 0: the one that writes the run's own files."""
    return jax.process_index() == 0


def allgather(values) -> np.ndarray:
    """(P, ...) int64: every process's `values`, in process order (identity with one process)."""
    values = np.asarray(values, np.int64)
    if jax.process_count() == 1:
        return values[None]
    from jax.experimental import multihost_utils
    return np.asarray(multihost_utils.process_allgather(values))


def host_leader() -> bool:
    """The lowest process of this host: the one that takes the host's run lock (train/run_lock.py)."""
    hosts = allgather(zlib.crc32(socket.gethostname().encode()))
    return int(np.flatnonzero(hosts == hosts[jax.process_index()])[0]) == jax.process_index()


def everyone(ok: bool) -> bool:
    """True when every process says ok (a refusal in one is a refusal in all, so none waits for it)."""
    return bool(allgather(int(ok)).min())


def barrier(name: str) -> None:
    """Wait for every process to get here (after process 0 wrote what the others then read)."""
    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils
    try:
        multihost_utils.sync_global_devices(name)
    except Exception as e:  # a process that stopped before it (a refusal of its own) times the barrier out
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise DistributedError(f"the run's processes did not all reach {name!r}: {first[:200]}") from None


@contextlib.contextmanager
def hold_run_lock(run_dir, *, create: bool, command: str):
    """train/run_lock.py's lock, one per host: with several processes, the lowest process of each host takes it
    for all of that host's processes (one flock per host and run directory); if any host is refused, every
    process is (RunInUse), so none waits for the refused ones."""
    if jax.process_count() == 1:
        with run_lock.hold(run_dir, create=create, command=command) as lock:
            yield lock
        return
    lock, error = None, None
    if host_leader():
        try:
            lock = run_lock.acquire(run_dir, create=create, command=command)
        except (run_lock.RunInUse, OSError) as e:
            error = e
    if not everyone(error is None):
        if lock is not None:
            run_lock.release(lock)
        raise error or run_lock.RunInUse(f"{run_dir} is in use on another host of the run ({command}); wait for it "
                                         "to end or stop it")
    try:
        yield lock
    finally:
        if lock is not None:
            run_lock.release(lock)
