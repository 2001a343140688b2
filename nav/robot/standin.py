"""A Duckiebot stand-in on loopback: a DTPS server with a DB21J's camera and wheel topics, for trying and testing
nav.run without a robot.

    python -m nav.robot.standin --name vitbot --port 11911 --record runs/wheels.jsonl
    python -m nav.run --run runs/cpu --source duckiebot:vitbot --host 127.0.0.1 --port 11911 --resolution 240

It publishes `<name>/sensor/camera/front_center/jpeg` at --fps (default 30): CBOR CompressedImage messages
(header.timestamp = the publishing time, format "jpeg", data = the --frame file, default the bundled
nav/assets/duckietown_frame.jpg, 640x480), and writes every message that arrives on
`<name>/actuator/wheels/base/pwm_filtered` as a JSON line to --record:
{"t": receive time, "left", "right", "latency_s": t minus header.txt.frame_timestamp (the stamp of the frame the
command answers; nav.robot.duckiebot sets it) or null}. Binds 127.0.0.1 only; ends by itself after --max-seconds.

Lines on stdin steer it (the tests do): `pause` stops the camera, `bad` publishes frames whose data is not a
JPEG instead, `resume` goes back to the JPEG, `quit` ends; each is echoed with its time.time(). It prints
`ready` once it serves, and `stopped` when it ends.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import threading
import time
from pathlib import Path

CAMERA_TOPIC = "sensor/camera/front_center/jpeg"  # as nav/robot/duckiebot.py and duckietown-sdk's DB21J
WHEELS_TOPIC = "actuator/wheels/base/pwm_filtered"
DEFAULT_FRAME = Path(__file__).resolve().parents[1] / "assets" / "duckietown_frame.jpg"  # nav/assets


class StandIn:
    def __init__(self, name: str, port: int, jpeg: bytes, fps: float, record):
        self.name, self.port, self.jpeg, self.fps, self.record = name, port, jpeg, fps, record
        self.paused, self.bad, self.done = False, False, asyncio.Event()

    async def serve(self, max_seconds: float):
        from dtps import context
        from dtps_http import Bounds, RawData

        self._raw = RawData
        ctx = await context("standin", urls=[f"create:http://127.0.0.1:{self.port}/"])
        camera = await (ctx / self.name / CAMERA_TOPIC).queue_create(bounds=Bounds.max_length(1))
        wheels = await (ctx / self.name / WHEELS_TOPIC).queue_create(bounds=Bounds.max_length(1))
        await wheels.subscribe(self._on_wheels)
        print("ready", flush=True)
        deadline, period = time.monotonic() + max_seconds, 1.0 / self.fps
        next_t = time.monotonic()
        try:
            while not self.done.is_set() and time.monotonic() < deadline:
                if self.bad:  # until `resume`: a single bad frame could be superseded before the loop takes it
                    await camera.publish(self._frame(b"this is not a JPEG"))
                elif not self.paused:
                    await camera.publish(self._frame(self.jpeg))
                next_t = max(next_t + period, time.monotonic() - period)  # fixed rate, no catching up
                await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        finally:
            await ctx.aclose()
            print("stopped", flush=True)

    def _frame(self, data: bytes):
        header = {"version": "1.0", "frame": "camera", "txt": None, "timestamp": time.time()}
        return self._raw.cbor_from_native_object({"header": header, "format": "jpeg", "data": data})

    async def _on_wheels(self, rd):
        t = time.time()
        msg = rd.get_as_native_object()
        stamp = ((msg.get("header") or {}).get("txt") or {}).get("frame_timestamp")
        line = {"t": t, "left": msg["left"], "right": msg["right"],
                "latency_s": None if stamp is None else round(t - stamp, 6)}
        self.record.write(json.dumps(line) + "\n")
        self.record.flush()

    def command(self, line: str):
        word = line.strip()
        print(f"{word} {time.time():.6f}", flush=True)  # when, on the clock of the wheel record (measurements)
        if word in ("pause", "resume", "bad"):
            self.paused, self.bad = word == "pause", word == "bad"
        elif word == "quit":
            self.done.set()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nav.robot.standin", description=__doc__.split("\n")[0])
    parser.add_argument("--name", required=True, help="the robot's name (the topics' first component)")
    parser.add_argument("--port", type=int, required=True, help="port on 127.0.0.1")
    parser.add_argument("--frame", type=Path, default=DEFAULT_FRAME, help="JPEG file served as the camera image")
    parser.add_argument("--fps", type=float, default=30.0, help="camera rate (default 30)")
    parser.add_argument("--record", type=Path, default=None, help="JSON lines of received wheel messages")
    parser.add_argument("--max-seconds", type=float, default=3600.0, help="end by itself after this long")
    args = parser.parse_args(argv)
    jpeg = args.frame.read_bytes()
    record = open(args.record, "w") if args.record else open(os.devnull, "w")
    standin = StandIn(args.name, args.port, jpeg, args.fps, record)

    async def run():
        loop = asyncio.get_running_loop()

        def read_stdin():  # a thread: stdin lines steer the stand-in on its loop
            for line in sys.stdin:
                loop.call_soon_threadsafe(standin.command, line)

        threading.Thread(target=read_stdin, daemon=True).start()
        await standin.serve(args.max_seconds)

    try:
        asyncio.run(run())
    finally:
        record.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
