"""Measure `nav.run --source duckiebot:...` through the robot stand-in: frame-in to command-out latency and the
fail-safe stop times.

    python -m nav.bench.robot_latency --run runs/cpu --resolution 240 --json runs/rl_f32.json
    python -m nav.bench.robot_latency --run runs/cpu --resolution 240 --compute-dtype bfloat16 --json runs/rl_bf16.json

Starts nav.robot.standin on a free 127.0.0.1 port and nav.run against it (both as child processes, killed at the
end), drives for --seconds, then: the camera pauses (stall), resumes, sends frames that are not JPEGs, resumes, the
stand-in is killed and restarted on the same port (dropped connection), and nav.run gets SIGINT. Times:

- latency: a wheel command's arrival at the stand-in minus the publishing time of the camera frame it answers
  (one clock: both are time.time() on this machine). It holds the camera message's trip, waiting for the loop's
  tick, JPEG decoding, nav.step, kinematics and the wheel message's trip.
- stall: the camera stopping (the stand-in's `pause`) -> the zero that arrives at the stand-in;
- bad frame: the publishing of the bad frame the loop took -> the zero answering it arrives (and from the
  switch to bad frames);
- dropped connection: the kill -> nav.run's "stop: lost connection" line (there is no robot left to stop), and
  the restart -> the first driving command the new stand-in receives;
- SIGINT: the signal -> the last message the robot receives (checked to be zero).
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

from cli import results_json

ROOT = Path(__file__).resolve().parents[2]  # the repository root
NAME = "standin"


class Proc:
    """A child process whose output lines are kept with their arrival time.time()."""

    def __init__(self, cmd, stdin=False):
        self.p = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            with self._cond:
                self.lines.append((time.time(), line.rstrip("\n")))
                self._cond.notify_all()

    def wait_for(self, fragment: str, timeout: float, after: float = 0.0) -> tuple[float, str]:
        def find():
            return next(((t, s) for t, s in self.lines if t >= after and fragment in s), None)

        with self._cond:
            found = self._cond.wait_for(find, timeout)
        if not found:
            seen = "\n".join(s for _, s in self.lines)
            raise RuntimeError(f"no line with {fragment!r} within {timeout} s:\n{seen}")
        return found

    def tell(self, word: str):
        self.p.stdin.write(word + "\n")
        self.p.stdin.flush()

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait(timeout=10)


def records(path: Path) -> list[dict]:
    return [json.loads(s) for s in path.read_text().splitlines() if s.endswith("}")] if path.exists() else []


def moving(m: dict) -> bool:
    return (m["left"], m["right"]) != (0.0, 0.0)


def wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.01)
    raise RuntimeError(f"timed out waiting for {what}")


def ms(seconds: float) -> float:
    return round(1e3 * seconds, 1)


def measure(args, tmp: Path) -> dict:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]

    def standin(record: Path) -> Proc:
        proc = Proc([sys.executable, "-m", "nav.robot.standin", "--name", NAME, "--port", str(port), "--record",
                     str(record), "--max-seconds", str(args.seconds + 120)], stdin=True)
        proc.wait_for("ready", 30)
        return proc

    first, second = tmp / "wheels.jsonl", tmp / "wheels_after.jsonl"
    bot = standin(first)
    run_cmd = [sys.executable, "-m", "nav.run", "--run", str(args.run), "--source", f"duckiebot:{NAME}", "--host",
               "127.0.0.1", "--port", str(port), "--rate", str(args.rate), "--task", args.task]
    run_cmd += ["--resolution", str(args.resolution)] if args.resolution else []
    run_cmd += ["--compute-dtype", args.compute_dtype] if args.compute_dtype else []
    run = Proc(run_cmd)
    procs = [bot, run]
    try:
        run.wait_for("nav.run: driving ", 120)
        wait(lambda: sum(map(moving, records(first))) > 5, 120, "driving")  # past compilation
        t_steady = time.time()
        time.sleep(args.seconds)
        steady = [m for m in records(first) if m["t"] > t_steady and m["latency_s"] is not None]
        lat = [m["latency_s"] for m in steady]
        ticks = [b["t"] - a["t"] for a, b in zip(steady, steady[1:])]

        bot.tell("pause")
        t_pause = float(bot.wait_for("pause ", 5)[1].split()[1])
        zero = wait(lambda: next((m for m in records(first) if m["t"] > t_pause and not moving(m)), None), 5,
                    "the stall's zero")
        bot.tell("resume")
        wait(lambda: any(moving(m) and m["t"] > zero["t"] for m in records(first)), 10, "driving again")
        bot.tell("bad")
        t_bad = float(bot.wait_for("bad ", 5)[1].split()[1])
        bad_zero = wait(lambda: next((m for m in records(first) if m["t"] > t_bad and not moving(m)
                                      and m["latency_s"] is not None), None), 5, "the bad frame's zero")
        bot.tell("resume")
        wait(lambda: any(moving(m) and m["t"] > bad_zero["t"] for m in records(first)), 10, "driving again")

        t_kill = time.time()
        bot.kill()
        t_lost = run.wait_for("stop: lost connection", 10, after=t_kill)[0]
        time.sleep(0.5)
        bot = standin(second)
        procs.append(bot)
        t_back = time.time()
        back = wait(lambda: next((m for m in records(second) if moving(m)), None), 15, "driving after restart")

        time.sleep(1.0)
        t_int = time.time()
        run.p.send_signal(signal.SIGINT)
        code = run.p.wait(timeout=30)
        time.sleep(0.2)
        after = [m for m in records(second) if m["t"] > t_int]
    finally:
        for p in procs:
            p.kill()
    quantile = lambda xs, q: sorted(xs)[min(len(xs) - 1, int(q * len(xs)))]
    loop_line = next((s for _, s in run.lines if "latency median" in s), "")
    return {
        "resolution": args.resolution, "compute_dtype": args.compute_dtype or "float32", "rate_hz": args.rate,
        "seconds": args.seconds, "commands": len(lat),
        "latency_ms": {"median": ms(statistics.median(lat)), "p90": ms(quantile(lat, 0.9)), "max": ms(max(lat))},
        "command_interval_ms_median": ms(statistics.median(ticks)),
        "loop": loop_line.removeprefix("nav.run: "),
        "stop_ms": {
            "camera_stall": ms(zero["t"] - t_pause),
            "bad_frame": ms(bad_zero["latency_s"]),
            "bad_frames_begin_to_zero": ms(bad_zero["t"] - t_bad),
            "dropped_connection_logged": ms(t_lost - t_kill),
            "reconnect_to_driving": ms(back["t"] - t_back),
            "sigint_to_last_message": ms(after[-1]["t"] - t_int) if after else None,
        },
        "last_message_zero": bool(after) and not moving(after[-1]),
        "exit_code": code,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nav.bench.robot_latency", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, type=Path, help="training run directory (or its model/)")
    parser.add_argument("--resolution", type=int, default=240)
    parser.add_argument("--compute-dtype", choices=("bfloat16",), default=None)
    parser.add_argument("--task", choices=("lane", "obstacles"), default="lane")
    parser.add_argument("--rate", type=float, default=15.0, help="nav.run's loop rate")
    parser.add_argument("--seconds", type=float, default=20.0, help="steady driving measured for the latency")
    parser.add_argument("--json", type=Path, default=None, help="write the numbers here")
    args = parser.parse_args(argv)
    if args.json:
        try:  # before the robot is driven; replaced only when it is this command's result
            results_json.check_json(args.json, "nav.bench.robot_latency", [("--run", args.run)])
        except ValueError as e:
            parser.error(str(e))
    with TemporaryDirectory() as tmp:
        result = measure(args, Path(tmp))
    print(json.dumps(result, indent=2))
    if args.json:
        results_json.write_json(args.json, result, "nav.bench.robot_latency", argv, [("--run", args.run)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
