"""`nav.run --source duckiebot:NAME` against a robot stand-in on 127.0.0.1 (nav/robot/standin.py, a DTPS server
with a DB21J's topics): wheels at the loop rate equal to the kinematics of the commands, and every fail-safe with
a real wheel channel: camera stall, bad frame, dropped connection (reconnect), robot gone (exit), SIGINT.

Everything runs on loopback, in processes started and killed here; every wait is bounded. The host is always
127.0.0.1: a test never resolves `<name>.local`."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from nav.robot.kinematics import Kinematics
from vitjax import heads, segmenter, vit

ROOT = Path(__file__).resolve().parents[1]
NAME = "vitbot"
RATE = 15.0  # nav.run's default loop rate
PERIOD = 1.0 / RATE
ZERO = (0.0, 0.0)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A 1-block ViT with a random head at 32x32: the link, not the driving, is under test. The head never
    predicts `hand` (class 6), so the robot drives (a random head's hand stop would send only zeros)."""
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("mlp", 7))
    key = jax.random.key(0)
    head = heads.init(jax.random.fold_in(key, 1), cfg.head)
    head["4"]["bias"] = head["4"]["bias"].at[6].set(-1e3)
    params = {"backbone": vit.init(key, cfg.backbone), "head": head}
    out = tmp_path_factory.mktemp("run") / "model"
    segmenter.save(out, params, cfg, tuple(f"c{i}" for i in range(7)), 32, {})
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Lines:
    """A process's stdout or stderr, read on a thread, each line with the time it arrived."""

    def __init__(self, stream):
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream):
        for line in stream:
            with self._cond:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                self._cond.notify_all()

    def wait_for(self, fragment: str, timeout: float, after: int = 0) -> tuple[float, int]:
        """(arrival time, index) of the first line from index `after` on containing `fragment`."""
        def find():
            hits = ((t, i) for i, (t, line) in enumerate(self.lines) if i >= after and fragment in line)
            return next(hits, None)

        with self._cond:
            found = self._cond.wait_for(find, timeout)
        assert found, f"no line with {fragment!r} within {timeout} s; got:\n" + "\n".join(self.text())
        return found

    def text(self) -> list[str]:
        with self._cond:
            return [line for _, line in self.lines]


class StandIn:
    """nav.robot.standin in its own process; `record` is the JSON-lines file of wheel messages it received."""

    def __init__(self, port: int, record: Path):
        self.record = record
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nav.robot.standin", "--name", NAME, "--port", str(port),
             "--record", str(record), "--max-seconds", "120"], cwd=ROOT, stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.out = Lines(self.proc.stdout)
        self.out.wait_for("ready", timeout=30)

    def tell(self, word: str):
        self.proc.stdin.write(word + "\n")
        self.proc.stdin.flush()

    def received(self) -> list[dict]:
        return [json.loads(line) for line in self.record.read_text().splitlines() if line.endswith("}")]

    def wait_received(self, predicate, timeout: float, what: str) -> list[dict]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.received()
            if predicate(got):
                return got
            time.sleep(0.02)
        raise AssertionError(f"the stand-in did not receive {what} within {timeout} s: {self.received()[-5:]}")

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


class NavRun:
    """`python -m nav.run --source duckiebot:NAME --host 127.0.0.1` in its own process."""

    def __init__(self, model_dir: Path, port: int, commands: Path, *extra: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nav.run", "--run", str(model_dir), "--source", f"duckiebot:{NAME}",
             "--host", "127.0.0.1", "--port", str(port), "--rate", str(RATE), "--commands", str(commands), *extra],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.err = Lines(self.proc.stderr)
        self.commands = commands

    def logged(self) -> list[tuple[float, float]]:
        return [(c["v"], c["omega"]) for c in map(json.loads, self.commands.read_text().splitlines())]

    def end(self, sig=signal.SIGINT, timeout: float = 20) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.proc.wait(timeout=timeout)

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


@pytest.fixture
def robot(tmp_path):
    """Start a stand-in (and, through the returned function, nav.run); kill whatever is left at the end."""
    port, started = free_port(), []

    def standin(record="wheels.jsonl"):
        s = StandIn(port, tmp_path / record)
        started.append(s)
        return s

    def nav_run(model_dir, *extra):
        run = NavRun(model_dir, port, tmp_path / "commands.jsonl", *extra)
        started.append(run)
        return run

    yield port, standin, nav_run
    for proc in reversed(started):
        proc.kill()


def pwm(messages) -> list[tuple[float, float]]:
    return [(m["left"], m["right"]) for m in messages]


def moving(m) -> bool:
    return (m["left"], m["right"]) != ZERO


def test_drives_at_the_loop_rate_with_the_kinematics_of_the_commands_and_sigint_stops_last(model_dir, robot):
    _, standin, nav_run = robot
    bot = standin()
    run = nav_run(model_dir)
    run.err.wait_for(f"driving lane at 32x32 from duckiebot:{NAME}", timeout=60)
    bot.wait_received(lambda got: len(got) > 45, timeout=30, what="45 wheel messages")
    assert run.end(signal.SIGINT) == 0
    assert "nav.run: stop: interrupted" in run.err.text()
    got, logged = bot.received(), run.logged()
    # The robot got: a zero when the link connected, then exactly the commands nav.step gave, through dt-core's
    # kinematics (the loop's own final zero included), then the link's confirmed zero on close.
    kin = Kinematics()
    assert pwm(got)[0] == ZERO and pwm(got)[-1] == ZERO
    assert pwm(got)[1:1 + len(logged)] == [kin.wheels(v, w) for v, w in logged]
    assert len(got) - len(logged) in (1, 2)  # the close's zero may replace the loop's final one before it is sent
    assert logged[-1] == ZERO and sum(v == pytest.approx(0.22) for v, _ in logged) > 30  # it drove
    # ... at the loop rate: the commands that answer frames come one period apart
    answered = [m["t"] for m in got if m["latency_s"] is not None]
    gaps = np.diff(answered[5:])  # after the first frames (compilation)
    assert abs(np.median(gaps) - PERIOD) < 0.15 * PERIOD, np.median(gaps)
    assert np.median([m["latency_s"] for m in got if m["latency_s"] is not None][5:]) < 2 * PERIOD


def test_camera_stall_and_bad_frame_stop_the_wheels_within_a_period(model_dir, robot):
    _, standin, nav_run = robot
    bot = standin()
    run = nav_run(model_dir)
    bot.wait_received(lambda got: sum(map(moving, got)) > 10, timeout=60, what="10 driving commands")
    bot.tell("pause")  # the camera stops; the connection stays
    _, i = run.err.wait_for("nav.run: stop: no frame within 0.067 s", timeout=5)
    got = bot.wait_received(lambda got: not moving(got[-1]), timeout=5, what="a zero after the stall")
    last_moving = max(k for k, m in enumerate(got) if moving(m))
    stop = got[last_moving + 1]
    assert not moving(stop) and stop["latency_s"] is None  # a fail-safe, not an answer to a frame
    # last drive command -> zero: the tick's sleep plus one period without a frame, with margin for a busy CPU
    assert stop["t"] - got[last_moving]["t"] < 3 * PERIOD, stop["t"] - got[last_moving]["t"]
    time.sleep(0.5)
    assert not any(map(moving, bot.received()[last_moving + 1:]))  # and it stays stopped
    n = len(bot.received())
    bot.tell("resume")
    _, i = run.err.wait_for("nav.run: driving again", timeout=5, after=i)
    bot.wait_received(lambda got: any(map(moving, got[n:])), timeout=5, what="driving after the stall")
    n = len(bot.received())
    bot.tell("bad")  # frames whose data is not a JPEG
    _, i = run.err.wait_for("nav.run: stop: bad frame: JPEG does not decode", timeout=5, after=i)
    bot.wait_received(lambda got: any(not moving(m) and m["latency_s"] is not None for m in got[n:]),
                      timeout=5, what="a zero answering a bad frame")
    bot.tell("resume")
    run.err.wait_for("nav.run: driving again", timeout=5, after=i)
    assert run.end(signal.SIGTERM) == 0
    assert pwm(bot.received())[-1] == ZERO


def test_a_dropped_connection_stops_and_reconnects(model_dir, robot, tmp_path):
    _, standin, nav_run = robot
    bot = standin()
    run = nav_run(model_dir)
    bot.wait_received(lambda got: sum(map(moving, got)) > 10, timeout=60, what="10 driving commands")
    bot.kill()  # the robot's server dies: no frames, and no wheel channel to send zero on
    _, i = run.err.wait_for("nav.run: stop: lost connection: reconnecting to the Duckiebot", timeout=5)
    n = len(run.logged())
    time.sleep(3 * PERIOD)
    assert run.logged()[n:] and set(run.logged()[n:]) == {ZERO}  # the loop keeps commanding zero
    assert run.proc.poll() is None  # and waits for the robot (--reconnect-timeout 10 s)
    back = standin("wheels_after.jsonl")  # the robot comes back on the same port
    run.err.wait_for("nav.run: robot link: reconnected to the Duckiebot", timeout=10, after=i)
    got = back.wait_received(lambda got: any(map(moving, got)), timeout=10, what="driving after the reconnect")
    assert not moving(got[0])  # first a zero: nothing from before the drop is replayed
    assert run.end(signal.SIGINT) == 0
    assert pwm(back.received())[-1] == ZERO


def test_a_robot_gone_for_good_ends_the_run_with_one_line(model_dir, robot):
    _, standin, nav_run = robot
    bot = standin()
    run = nav_run(model_dir, "--reconnect-timeout", "1.5")
    bot.wait_received(lambda got: sum(map(moving, got)) > 5, timeout=60, what="5 driving commands")
    t_kill = time.monotonic()
    bot.kill()
    run.err.wait_for("nav.run: stop: lost connection", timeout=5)
    assert run.proc.wait(timeout=15) == 1 and time.monotonic() - t_kill < 10  # no hang
    last = run.err.text()[-1]
    assert last.startswith(f"nav.run: error: lost the Duckiebot {NAME} at 127.0.0.1:")
    assert "no connection for 1.5 s" in last
    assert run.logged()[-1] == ZERO and ZERO in run.logged()[-5:]


@pytest.mark.parametrize("serve, fragment", [(False, "cannot connect to 127.0.0.1:"),
                                             (True, "has no topic otherbot/sensor/camera/front_center/jpeg")])
def test_an_unreachable_robot_is_a_one_line_error(model_dir, robot, tmp_path, serve, fragment):
    port, standin, _ = robot
    if serve:
        standin()  # a robot, but not the one asked for
    name = "otherbot" if serve else NAME
    commands = tmp_path / "commands.jsonl"
    commands.write_text('{"t": 0.0, "v": 0.0, "omega": 0.0}\n')  # an earlier log: a refused run leaves it be
    before = _digest(model_dir) | _digest(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "nav.run", "--run", str(model_dir), "--source", f"duckiebot:{name}", "--host",
         "127.0.0.1", "--port", str(port), "--reconnect-timeout", "1", "--commands", str(commands)], cwd=ROOT,
        capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    last = proc.stderr.splitlines()[-1]
    assert last.startswith(f"nav.run: error: no camera frame from the Duckiebot {name} at 127.0.0.1:")
    assert fragment in last and "Traceback" not in proc.stderr
    assert _digest(model_dir) | _digest(tmp_path) == before


def _digest(root: Path) -> dict:
    """{path: sha256} of every file under root."""
    import hashlib

    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_robot_source_needs_a_name(model_dir, capsys):
    from nav import run as nav_run

    assert nav_run.main(["--run", str(model_dir), "--source", "duckiebot:", "--host", "127.0.0.1"]) == 2
    assert "give the robot's name, duckiebot:NAME" in capsys.readouterr().err


def test_the_latency_measurement_runs(model_dir, tmp_path):
    """`python -m nav.bench.robot_latency` (the README's measurement) end to end, briefly, with the small model."""
    out = tmp_path / "latency.json"
    proc = subprocess.run([sys.executable, "-m", "nav.bench.robot_latency", "--run", str(model_dir), "--resolution",
                           "32", "--seconds", "1", "--json", str(out)], cwd=ROOT, capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["command"].startswith("python -m nav.bench.robot_latency") and result["exit_code"] == 0
    assert result["last_message_zero"] and result["commands"] > 5
    assert 0 < result["latency_ms"]["median"] < 1000 and all(v is not None for v in result["stop_ms"].values())
