"""The fixed-rate robot loop, with its fail-safes.

Every tick: take the newest frame, run the policy (one compiled call), send (v, omega). The wheels get
(0, 0) instead, and the loop says why, when:
  - no frame arrives within `frame_timeout` (default one period): a lost camera stops the robot (a source that
    knows why, e.g. a dropped robot connection, says so in its `fault`);
  - the frame has the wrong shape, dtype, or NaN/Inf values;
  - the policy raises, or returns a non-finite command.
(0, 0) is also the last command sent, whatever ends the loop: end of input, Ctrl-C (SIGINT), SIGTERM, a
source lost for good (SourceLost: stats["lost"] says why) or an error. Per-frame latency (frame in -> command
ready) is recorded.

While it runs (in the main thread) the loop owns SIGINT and SIGTERM: both end it, even when the process was
started with SIGINT ignored (a background job of a non-interactive shell is), so `kill -INT` stops the wheels
however the loop was launched. The caller's handlers come back when it returns.
"""

from __future__ import annotations

import math
import signal
import time

from nav.robot.frame_sources import SourceLost, stream_frame_problem


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _signal_as_interrupt(signum, frame):
    raise KeyboardInterrupt


def run_loop(source, wheels, policy, *, rate_hz: float = 15.0, max_frames: int | None = None,
             frame_timeout: float | None = None, on_frame=None, log=print) -> dict:
    """Drive until the source is exhausted, `max_frames` frames were driven on, or an interrupt.

    on_frame(frame, out, v, omega) is called after each command (overlay recording). Returns stats:
    frames, stops (fail-safe stops by reason), latencies_s (per driven frame), reason (why it ended)."""
    period = 1.0 / rate_hz
    frame_timeout = period if frame_timeout is None else frame_timeout
    stats = {"frames": 0, "stops": {}, "latencies_s": [], "reason": "end of input"}
    expected_shape, stopped_for = None, None
    previous = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    try:
        for sig in STOP_SIGNALS:
            signal.signal(sig, _signal_as_interrupt)
    except ValueError:  # not the main thread: signal handling stays the caller's
        previous = {}
    next_tick = time.monotonic()

    driven_at = None  # when the frame of the policy's last command came (None: since then the wheels were stopped)

    def stop(reason):
        nonlocal stopped_for, driven_at
        wheels.send(0.0, 0.0)
        driven_at = None
        stats["stops"][reason.split(":")[0]] = stats["stops"].get(reason.split(":")[0], 0) + 1
        if reason != stopped_for:  # say it once per fault, not every tick
            log(f"stop: {reason}")
        stopped_for = reason

    try:
        while max_frames is None or stats["frames"] < max_frames:
            frame = source.latest(timeout=frame_timeout)
            t0 = time.monotonic()
            if frame is None:
                if source.exhausted:
                    break
                stop(getattr(source, "fault", None) or f"no frame within {frame_timeout:.3f} s")
                continue
            problem = stream_frame_problem(frame, expected_shape)
            if problem:
                stop(f"bad frame: {problem}")
                continue
            expected_shape = frame.shape
            if driven_at is not None and hasattr(policy, "held"):  # a state that moves with time: how long
                policy.held(t0 - driven_at)  # the robot moved (under the last command, mostly) since that frame
            try:
                v, omega, out = policy(frame)
            except Exception as e:  # a model failure must stop the wheels, not the process
                stop(f"model error: {type(e).__name__}: {' '.join(str(e).split())[:200]}")
                continue
            if not (math.isfinite(v) and math.isfinite(omega)):
                stop(f"model error: non-finite command ({v}, {omega})")
                continue
            stats["latencies_s"].append(time.monotonic() - t0)  # frame in -> command ready
            wheels.send(v, omega)
            driven_at = t0
            stats["frames"] += 1
            if stopped_for is not None:
                log("driving again")
                stopped_for = None
            if on_frame is not None:
                on_frame(frame, out, v, omega)
            next_tick += period
            time.sleep(max(0.0, next_tick - time.monotonic()))
            next_tick = max(next_tick, time.monotonic() - period)  # after a slow frame, do not try to catch up
        else:
            stats["reason"] = f"{max_frames} frames"
    except KeyboardInterrupt:
        stats["reason"] = "interrupted"
        log("stop: interrupted")
    except SourceLost as e:  # e.g. a robot unreachable past its reconnect timeout: end the run, say why
        stats["reason"], stats["lost"] = "source lost", str(e)
        log(f"stop: {e}")
    finally:
        wheels.send(0.0, 0.0)  # always the last command
        for sig, handler in previous.items():
            if handler is not None:  # None: set outside Python, nothing to put back
                signal.signal(sig, handler)
    return stats


def latency_summary(latencies_s) -> str:
    if not latencies_s:
        return "no frames driven"
    ms = sorted(1e3 * t for t in latencies_s)
    pick = lambda q: ms[min(len(ms) - 1, int(q * len(ms)))]
    return f"{len(ms)} frames, latency median {pick(0.5):.1f} ms, p90 {pick(0.9):.1f} ms, max {ms[-1]:.1f} ms"
