"""Several processes on loopback (train/distributed.py): 2 processes x 2 simulated CPU devices over gloo give the
weights of 1 process x 4 devices, for train.run and train.pretrain; a killed and restarted 2-process pretraining
ends exactly where an uninterrupted one does; a process that dies ends the other within the coordinator timeout,
with one line (train/peer_watch.py)."""

import argparse
import json
import os
import re
import signal
import time

import jax
import numpy as np
import pytest

from cli.exit_codes import EXIT_PEER_LOST
from train import distributed, local_cluster, peer_watch
from train.datasets import synthetic_voc
from vitjax import segmenter, vit

FRAMES = local_cluster.ROOT / "data" / "duckietown_sim" / "train" / "JPEGImages"
RUN = ["--init", "random", "--blocks", "1", "--resolution", "32", "--epochs-head", "1", "--epochs-finetune", "1",
       "--epoch-size", "8", "--batch-size", "4", "--workers", "1"]  # 2 steps per phase
PRETRAIN = ["--init", "random", "--preset", "cpu", "--blocks", "1", "--global-size", "32", "--local-size", "16",
            "--local-crops-number", "2", "--batch-size", "4", "--epochs", "2", "--epoch-size", "8", "--out-dim", "128",
            "--head-hidden", "64", "--bottleneck", "32", "--workers", "1"]  # 2 steps per epoch
ROUNDING = 1e-5  # float32: the gradient all-reduce sums in another order over 2 x 2 than over 1 x 4
# the suite's one XLA cache (tests/conftest.py): later processes skip compiling
CACHED = dict(os.environ, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


def launch(module, args, processes, devices, extra=lambda i: ()):
    return local_cluster.launch(module, args, processes, devices, extra, env=CACHED)


finish = local_cluster.finish


def run_ok(module, args, processes, devices, extra=lambda i: ()):
    done = finish(launch(module, args, processes, devices, extra))
    for code, _, err in done:
        assert code == 0, err[-3000:]
    return done


def max_diff(a, b) -> float:
    return max(jax.tree.leaves(jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x) - np.asarray(y)))),
                                            a, b)))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return synthetic_voc.write(tmp_path_factory.mktemp("voc") / "voc", size=48,
                               counts=(("train", 6), ("val", 3), ("test", 3)))


def test_train_run_two_processes_equal_one(data, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    run_ok("train.run", ["--data", data, "--out", one, *RUN], 1, 4)
    done = run_ok("train.run", ["--data", data, "--out", two, *RUN], 2, 2)
    # process 0 reports, and writes the run's files; process 1 prints nothing (one CI run saw a lone "\n" on its
    # stdout, written by no print of ours: whitespace is not a report)
    assert "test (" in done[0][1] and done[1][1].strip() == ""
    assert not any("Gloo" in err or "Check failure" in err for _, _, err in done)
    diff = max_diff(segmenter.load(one).params, segmenter.load(two).params)
    print(f"train.run 2x2 vs 1x4: max |weight difference| {diff:.3g}")
    assert diff < ROUNDING
    records = [[json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()] for d in (one, two)]
    assert [(r["phase"], r["epoch"]) for r in records[1]] == [("head", 1), ("finetune", 1)]
    assert np.allclose([r["train_loss"] for r in records[0]], [r["train_loss"] for r in records[1]], atol=1e-5)
    tests = [json.loads((d / "test_metrics.json").read_text()) for d in (one, two)]
    assert tests[0]["patches"] == tests[1]["patches"] and abs(tests[0]["miou"] - tests[1]["miou"]) < 1e-6


def test_pretrain_two_processes_equal_one_and_resume_exactly(tmp_path):
    one, two, again = tmp_path / "one", tmp_path / "two", tmp_path / "again"
    run_ok("train.pretrain", ["--frames", FRAMES, "--out", one, *PRETRAIN], 1, 4)
    run_ok("train.pretrain", ["--frames", FRAMES, "--out", two, *PRETRAIN], 2, 2)
    diff = max_diff(vit.load(one / "backbone")[0], vit.load(two / "backbone")[0])
    print(f"train.pretrain 2x2 vs 1x4: max |weight difference| {diff:.3g}")
    assert diff < ROUNDING
    # both processes killed in epoch 2 (step 3 of 4), then both restarted: the weights of the uninterrupted run
    killed = finish(launch("train.pretrain", ["--frames", FRAMES, "--out", again, *PRETRAIN, "--kill-at-step", "3"],
                           2, 2))
    # each dies by its own SIGKILL, or, when the other went first, by the coordination service's abort
    assert {code for code, _, _ in killed} <= {137, EXIT_PEER_LOST} and 137 in {c for c, _, _ in killed}, \
        [err[-2000:] for _, _, err in killed]
    run_ok("train.pretrain", ["--out", again, "--resume"], 2, 2)
    resumed = max_diff(vit.load(two / "backbone")[0], vit.load(again / "backbone")[0])
    print(f"train.pretrain 2x2 resumed vs uninterrupted: max |weight difference| {resumed:.3g}")
    assert resumed == 0.0
    lines = [json.loads(x)["epoch"] for x in (again / "metrics.jsonl").read_text().splitlines()]
    assert lines == [1, 2]


@pytest.mark.parametrize("dead", [1, 0])  # 0: the coordinator itself
def test_a_dead_process_ends_the_other_with_one_line(tmp_path, dead):
    timeout = 5
    procs = launch("train.pretrain", ["--frames", FRAMES, "--out", tmp_path / "run", *PRETRAIN, "--epochs", "20",
                                      "--coordinator-timeout", timeout], 2, 2,
                   extra=lambda i: ["--kill-at-step", "1"] if i == dead else [])
    code, _, err = finish([procs[dead]])[0]
    assert code == 137, err[-2000:]  # it SIGKILLed itself in its first epoch
    died = time.monotonic()
    code, _, err = finish([procs[1 - dead]], timeout=120)[0]
    took = time.monotonic() - died
    last = err.strip().splitlines()[-1]
    print(f"process {1 - dead} exited {took:.1f} s after process {dead} died, with: {last}")
    assert code == EXIT_PEER_LOST, err[-3000:]
    assert took < 6 * timeout  # a failed collective, or the heartbeat timeout and the abort: not a hang
    assert last.startswith("train.pretrain: error: the run's processes lost one of them"), err[-3000:]
    said = [line for line in err.splitlines() if not line.startswith(("dino ", "train.pretrain: warning"))]
    assert said == [last], err[-3000:]  # one line: no traceback, no abort page


@pytest.mark.parametrize("flags, said", [
    (["--coordinator", "127.0.0.1:1234"], "go together"),
    (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "is not HOST:PORT"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "must be in 0 .. --num-processes - 1"),
    (["--coordinator-timeout", "0"], "--coordinator-timeout must be >= 1"),
])
def test_bad_process_flags_are_one_line(flags, said):
    parser = argparse.ArgumentParser()
    distributed.add_flags(parser)
    with pytest.raises(distributed.DistributedError, match=re.escape(said)) as e:
        distributed.check_flags(parser.parse_args(flags))
    assert "\n" not in str(e.value)


def test_one_process_without_flags_is_unchanged(monkeypatch):
    monkeypatch.delenv("SLURM_STEP_NUM_TASKS", raising=False)
    parser = argparse.ArgumentParser()
    distributed.add_flags(parser)
    assert not distributed.requested(parser.parse_args([]))
    monkeypatch.setenv("SLURM_STEP_NUM_TASKS", "8")  # inside srun: JAX reads the processes from SLURM
    assert distributed.requested(parser.parse_args([]))


FAKE_REPORT = [  # a service log line and gRPC's continuation lines, as the survivors of a dead coordinator print
    "{level}1223 23:05:01.123456 4242 {file}:123] GetKeyValue failed: UNAVAILABLE: Socket closed",
    "Additional GRPC error information from remote target coordination_service:",
    ":UNKNOWN:Error received from peer {{grpc_status:14}}"]
FAKE_ABORT = ["F1223 23:05:01.2 4242 client.h:80] Terminating process because the JAX distributed service detected "
              "fatal errors. absl::Status: UNAVAILABLE: Socket closed", "*** Check failure stack trace: ***"]


@pytest.mark.parametrize("level, file, ends, reason", [
    ("E", "coordination_service_agent.cc", "exit", "UNAVAILABLE"),  # the child finds the lost peer itself
    ("W", "preemption_sync_manager.cc", "abort", "JAX distributed service: UNAVAILABLE: Socket closed"),
])
def test_the_runtimes_report_of_a_lost_peer_becomes_one_line(tmp_path, monkeypatch, capfd, level, file, ends,
                                                              reason):
    """What the survivors of a dead process print (held lines of the runtime, then the child's own line and exit
    EXIT_PEER_LOST, or the service's abort) is one line after the run's own output."""
    lines = [x.format(level=level, file=file) for x in FAKE_REPORT]
    end = (f"print('fake_peer: error: the run\\'s processes lost one of them ({reason})', file=sys.stderr); "
           f"sys.exit({EXIT_PEER_LOST})" if ends == "exit" else
           f"print({chr(10).join(FAKE_ABORT)!r}, file=sys.stderr); sys.stderr.flush(); os.abort()")
    (tmp_path / "fake_peer.py").write_text(
        "import os, sys\nprint('[Gloo] Rank 1'); print(' is connected to 3 peer ranks. Expected number of "
        "connected peer ranks is : 3')\nprint('dino epoch 1', file=sys.stderr)\n"
        f"print({chr(10).join(lines)!r}, file=sys.stderr)\n{end}\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    before = signal.getsignal(signal.SIGINT)
    assert peer_watch.watch("fake_peer", []) == EXIT_PEER_LOST
    assert signal.getsignal(signal.SIGINT) is before  # the watcher's forwarding handlers are gone again
    said = capfd.readouterr()
    assert said.out == ""  # gloo's connection note, even split over two lines by its threads' writes
    err = said.err.splitlines()
    assert err[0] == "dino epoch 1" and len(err) == 2, err
    assert err[1].startswith(f"fake_peer: error: the run's processes lost one of them ({reason}")
