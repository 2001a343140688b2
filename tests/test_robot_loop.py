"""The robot loop's fail-safes with fake sources, sinks and policies; Ctrl-C in a real process."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from nav.robot import loop as robot_loop

RATE = 50.0  # Hz: a period of 20 ms


class Wheels:
    def __init__(self):
        self.sent = []  # (time, v, omega)

    def send(self, v, omega):
        self.sent.append((time.monotonic(), v, omega))


class Script:
    """A source that plays a list: frames, or None for 'nothing arrives' (the camera stalls)."""

    def __init__(self, items):
        self.items = list(items)

    @property
    def exhausted(self):
        return not self.items

    def latest(self, timeout):
        if not self.items:
            return None
        item = self.items.pop(0)
        if item is None:
            time.sleep(timeout)
        return item


def frame(h=24, w=32, dtype=np.uint8, value=100):
    return np.full((h, w, 3), value, dtype)


def forward(frame):
    return 0.2, 1.0, {}


def test_drives_and_ends_with_a_stop():
    wheels = Wheels()
    stats = robot_loop.run_loop(Script([frame()] * 3), wheels, forward, rate_hz=RATE)
    assert [(v, w) for _, v, w in wheels.sent] == [(0.2, 1.0)] * 3 + [(0.0, 0.0)]
    assert stats["frames"] == 3 and stats["reason"] == "end of input" and len(stats["latencies_s"]) == 3


class Timed:
    """A policy whose state moves with time: it records each `held` (how long its last command acted)."""

    def __init__(self, slow_s=0.0):
        self.held_s, self.slow_s = [], slow_s

    def held(self, seconds):
        self.held_s.append(seconds)

    def __call__(self, f):
        time.sleep(self.slow_s)
        return forward(f)


def test_a_timed_policy_hears_how_long_each_command_acted():
    """The time from the frame of its last command to this frame: one period at the loop rate, a model slower
    than the period: its compute time; after a stop nothing (the wheels were stopped, not driven by it)."""
    wheels = Wheels()
    fast, slow = Timed(), Timed(slow_s=3 / RATE)
    robot_loop.run_loop(Script([frame()] * 4), wheels, fast, rate_hz=RATE)
    assert len(fast.held_s) == 3 and all(0.5 / RATE < s < 2.0 / RATE for s in fast.held_s)
    robot_loop.run_loop(Script([frame()] * 3), wheels, slow, rate_hz=RATE)
    assert len(slow.held_s) == 2 and all(2.9 / RATE < s < 5 / RATE for s in slow.held_s)
    stalled = Timed()
    robot_loop.run_loop(Script([frame(), None, frame(), frame()]), wheels, stalled, rate_hz=RATE)
    assert len(stalled.held_s) == 1  # only the frame after a driven one


def test_lost_camera_stops_within_one_period():
    wheels, logs = Wheels(), []
    stats = robot_loop.run_loop(Script([frame(), None, None, frame()]), wheels, forward, rate_hz=RATE, log=logs.append)
    commands = [(v, w) for _, v, w in wheels.sent]
    assert commands == [(0.2, 1.0), (0.0, 0.0), (0.0, 0.0), (0.2, 1.0), (0.0, 0.0)]
    gap = wheels.sent[1][0] - wheels.sent[0][0]
    assert gap <= 2.5 / RATE  # the tick's sleep plus the 1-period frame timeout
    assert logs[0] == "stop: no frame within 0.020 s" and logs.count(logs[0]) == 1  # said once per fault
    assert "driving again" in logs and stats["stops"] == {"no frame within 0.020 s": 2}


@pytest.mark.parametrize(
    "bad, reason",
    [
        (frame(24, 40), "bad frame: frame shape (24, 40, 3) differs from the stream's (24, 32, 3)"),
        (np.zeros((24, 32)), "bad frame: frame of shape (24, 32) is not (H, W, 3)"),
        (frame(dtype=np.float32, value=np.nan), "bad frame: frame contains NaN or Inf"),
    ],
)
def test_bad_frames_stop_the_wheels(bad, reason):
    wheels, logs = Wheels(), []
    robot_loop.run_loop(Script([frame(), bad, frame()]), wheels, forward, rate_hz=RATE, log=logs.append)
    assert [(v, w) for _, v, w in wheels.sent] == [(0.2, 1.0), (0.0, 0.0), (0.2, 1.0), (0.0, 0.0)]
    assert logs[0] == f"stop: {reason}"


def test_model_errors_stop_the_wheels():
    calls = []

    def flaky(f):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("device lost\nsecond line")
        if len(calls) == 3:
            return float("nan"), 0.0, {}
        return forward(f)

    wheels, logs = Wheels(), []
    robot_loop.run_loop(Script([frame()] * 4), wheels, flaky, rate_hz=RATE, log=logs.append)
    assert [(v, w) for _, v, w in wheels.sent] == [(0.2, 1.0), (0.0, 0.0), (0.0, 0.0), (0.2, 1.0), (0.0, 0.0)]
    assert logs[:2] == ["stop: model error: RuntimeError: device lost second line",
                        "stop: model error: non-finite command (nan, 0.0)"]


@pytest.mark.parametrize("sigint_at_start", [signal.SIG_DFL, signal.SIG_IGN], ids=["default", "ignored"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_sends_zero_last(tmp_path, sig, sigint_at_start):
    """A real process on an endless source; SIGINT or SIGTERM must leave (0, 0) as the final command, also
    when the process started with SIGINT ignored (as a background job of a non-interactive shell does)."""
    log = tmp_path / "commands.txt"
    # The child sets its own SIGINT disposition: a preexec_fn would fork this JAX-threaded worker.
    script = textwrap.dedent(f"""
        import signal
        signal.signal(signal.SIGINT, signal.{"SIG_IGN" if sigint_at_start == signal.SIG_IGN else "default_int_handler"})
        import numpy as np, sys
        from nav.robot import loop as robot_loop
        class Endless:
            exhausted = False
            def latest(self, timeout):
                return np.zeros((8, 8, 3), np.uint8)
        class Wheels:
            def __init__(self): self.f = open({str(log)!r}, "w")
            def send(self, v, w): self.f.write(f"{{v}} {{w}}\\n"); self.f.flush()
        def policy(f, said=[]):  # "ready" once the loop runs, so its handlers are in place
            if not said:
                said.append(print("ready", flush=True))
            return 0.2, 1.0, {{}}
        stats = robot_loop.run_loop(Endless(), Wheels(), policy, rate_hz=100)
        print(stats["reason"], flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.5)
    proc.send_signal(sig)
    try:  # generous: CI runs this beside another worker's heavy test
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0 and out.splitlines()[-2:] == ["stop: interrupted", "interrupted"]
    lines = log.read_text().splitlines()
    assert len(lines) > 5 and lines[-1] == "0.0 0.0" and lines[-2] == "0.2 1.0"


def test_the_callers_signal_handlers_come_back():
    def mine(signum, frame):
        pass
    saved = {sig: signal.getsignal(sig) for sig in robot_loop.STOP_SIGNALS}
    try:
        signal.signal(signal.SIGINT, mine)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        seen = []
        robot_loop.run_loop(Script([frame()] * 2), Wheels(), lambda f: seen.append(
            [signal.getsignal(s) for s in robot_loop.STOP_SIGNALS]) or (0.1, 0.0, {}), rate_hz=1000, log=lambda m: None)
        assert seen and all(h == [robot_loop._signal_as_interrupt] * 2 for h in seen)  # the loop's while it runs
        assert signal.getsignal(signal.SIGINT) is mine and signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
