"""A Duckiebot through duckietown-sdk: its camera is the frame source, its wheels the sink, with the fail-safes.

    python -m nav.run --run runs/cpu --source duckiebot:vitbot --host vitbot.local --task lane --resolution 240

    link = DuckiebotLink("vitbot", host="vitbot.local", port=11911, kinematics=Kinematics())
    frame = link.latest(timeout=1 / 15)   # (480, 640, 3) uint8 RGB, or None: nothing new (link.fault says why)
    link.send(0.22, 0.5)                  # (v, omega) -> kinematics -> <robot>/actuator/wheels/base/pwm_filtered
    link.close()                          # zero wheels, acknowledged by the robot, then disconnect

Topics (DB21J in duckietown-sdk 0.2.0): the camera `<robot>/sensor/camera/front_center/jpeg` (CBOR
CompressedImage, JPEG; the SDK's decoder gives BGR, converted here to RGB) and the wheels
`<robot>/actuator/wheels/base/pwm_filtered` (CBOR DifferentialPWM, left/right duty cycles in [-1, 1]).

Why not `DB21J(...).motors.set_pwm()`: the SDK's motor driver fills an asyncio.Queue of one from the caller's
thread. put_nowait from outside its event loop does not wake that loop, so a command waits until something else
does (the next camera frame): with the camera gone, a fail-safe stop is never delivered. A full queue drops the
newer command, and its publisher never comes back after a dropped connection. So this link keeps the SDK's
connection and event loop (`DTPS.get_connector`: one loop thread per process, the DTPS context for
http://HOST:PORT/) and its JPEG decoder, and runs its own publisher on that loop: each command is handed to the
loop with call_soon_threadsafe, the newest replaces one not yet sent, and every push waits for the robot's
acknowledgement, so `close()` knows that the last message the robot received is zero.

Fail-safes here (the robot loop adds the rest): a dropped connection makes `latest()` return None with `fault`
saying so (the loop sends zero), the link reconnects by itself and sends zero first, and after
`reconnect_timeout` seconds without the robot `latest()` raises SourceLost. If the loop sends nothing for
`command_timeout` seconds (a hung model), the link itself stops the wheels.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from typing import NamedTuple

import cv2
import numpy as np

from nav.robot.frame_sources import SourceError, SourceLost
from nav.robot.duckiebot_flags import DEFAULT_PORT
from nav.robot.kinematics import FIELDS, Kinematics

CAMERA_TOPIC = ("sensor", "camera", "front_center", "jpeg")
WHEELS_TOPIC = ("actuator", "wheels", "base", "pwm_filtered")
ATTEMPT_TIMEOUT_S = 2.0  # one connection attempt; a robot that does not answer must not stall reconnecting
PUSH_TIMEOUT_S = 1.0  # a wheel message unacknowledged this long means the connection is gone
RETRY_S = 0.25  # between reconnection attempts
INSTALL_HINT = "install the robot extra: pip install -e '.[robot]' and, as root, bash nav/robot_setup.sh"


class Command(NamedTuple):
    left: float
    right: float
    frame_stamp: float | None  # the camera stamp of the frame this command answers (None: a fail-safe)
    seq: int


class DuckiebotLink:
    exhausted = False  # a live robot never runs out of frames; a lost one raises SourceLost

    def __init__(self, name: str, host: str, port: int = DEFAULT_PORT, kinematics: Kinematics | None = None,
                 reconnect_timeout: float = 10.0, command_timeout: float = 1.0, log=print):
        try:  # the SDK is an optional extra; its JPEG module loads libturbojpeg at import
            from duckietown.sdk.middleware.dtps.base import DTPS
            from duckietown.sdk.utils.jpeg import JPEG
            from duckietown_messages.actuators import DifferentialPWM
            from duckietown_messages.standard.header import Header
        except (ImportError, RuntimeError, OSError) as e:
            raise SourceError(f"duckiebot:{name} needs duckietown-sdk ({type(e).__name__}: {e}); "
                              f"{INSTALL_HINT}") from None
        for logger in ("dtps", "dtps_http", "duckietown-sdk"):  # the SDK turns them to DEBUG on stderr; every
            logging.getLogger(logger).setLevel(logging.CRITICAL)  # failure is reported here, in one line
        self.name, self.host, self.port = name, host, port
        self.where = f"{name} at {host}:{port}"
        self.kinematics = kinematics or Kinematics()
        self.reconnect_timeout, self.command_timeout = reconnect_timeout, command_timeout
        self.log = log
        self.fault: str | None = None  # why the last latest() returned None, when it is more than "nothing new"
        self._decode, self._message, self._header = JPEG.decode, DifferentialPWM, Header
        # Shared between the caller's thread and the SDK's loop thread, under _cond:
        self._cond = threading.Condition()
        self._payload, self._stamp, self._seq, self._taken = None, None, 0, 0  # newest camera message
        self._connected, self._down_since, self._down_why = False, time.monotonic(), "not connected yet"
        self._acked = 0  # seq of the newest command the robot acknowledged
        self._taken_stamp = None  # stamp of the frame latest() returned, for the next command
        self._cmd_seq = 0
        # Touched only on the loop thread:
        self._pending: Command | None = None
        self._last_sent: Command | None = None
        self._publisher = self._subscription = None
        self._closing = False
        self._connector = DTPS.get_connector(host, port)  # no traffic yet: the context only knows the URL
        self._loop = DTPS._loop  # the SDK's event loop (its thread runs it): the only place we publish from
        asyncio.run_coroutine_threadsafe(self._start(), self._loop).result(timeout=5)
        with self._cond:
            got_frame = self._cond.wait_for(lambda: self._seq > 0 and self._connected, reconnect_timeout)
            why = self._down_why if not self._connected else "connected, but the camera sends nothing"
        if not got_frame:
            self.close(confirm=False)
            raise SourceError(f"no camera frame from the Duckiebot {self.where} within {reconnect_timeout:g} s: "
                              f"{why}")

    # ---- the caller's side (the robot loop's thread) ----

    def latest(self, timeout: float):
        """The newest camera frame, RGB, if one came since the last call (waiting up to `timeout` s); else None."""
        with self._cond:
            self._cond.wait_for(lambda: self._seq > self._taken, timeout)
            payload, stamp = (self._payload, self._stamp) if self._seq > self._taken else (None, None)
            self._taken = self._seq
            connected, down_for = self._connected, time.monotonic() - self._down_since
        self.fault = None if connected else f"lost connection: reconnecting to the Duckiebot {self.where}"
        if not connected and down_for > self.reconnect_timeout:
            raise SourceLost(f"lost the Duckiebot {self.where}: no connection for {self.reconnect_timeout:g} s "
                             f"({self._down_why})")
        if payload is None:
            return None
        try:
            if not isinstance(payload, (bytes, bytearray)):
                raise ValueError(f"the camera message is not a CompressedImage ({payload})")
            bgr = self._decode(bytes(payload))
            if not (isinstance(bgr, np.ndarray) and bgr.ndim == 3 and bgr.shape[-1] == 3):
                raise ValueError(f"decoded to {getattr(bgr, 'shape', type(bgr).__name__)}, not (H, W, 3)")
        except Exception as e:  # a corrupt JPEG is a bad frame, not a crash
            self.fault = f"bad frame: JPEG does not decode: {' '.join(str(e).split())[:120]}"
            with self._cond:
                self._taken_stamp = stamp  # the stop answers this frame
            return None
        with self._cond:
            self._taken_stamp = stamp
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def send(self, v: float, omega: float) -> None:
        """Hand (v, omega) to the SDK's loop as wheel duty cycles; returns at once (the loop thread pushes it)."""
        if not (math.isfinite(v) and math.isfinite(omega)):  # the loop checks too; an actuator checks again
            v, omega = 0.0, 0.0
        left, right = self.kinematics.wheels(v, omega)
        with self._cond:
            self._cmd_seq += 1
            cmd = Command(left, right, self._taken_stamp, self._cmd_seq)
            self._taken_stamp = None
        try:
            self._loop.call_soon_threadsafe(self._offer, cmd)
        except RuntimeError:  # the loop is closed: the process is exiting
            pass

    def close(self, confirm: bool = True) -> None:
        """Zero the wheels, wait (up to 2 * PUSH_TIMEOUT_S) until the robot acknowledges it, then disconnect."""
        if confirm:
            self.send(0.0, 0.0)
            with self._cond:
                seq = self._cmd_seq
                if not self._cond.wait_for(lambda: self._acked >= seq or not self._connected, 2 * PUSH_TIMEOUT_S):
                    self.log(f"robot link: the final stop was not acknowledged by the Duckiebot {self.where}")
                elif self._acked < seq:
                    self.log(f"robot link: the final stop was not sent: {self.where} is not connected")
        try:
            asyncio.run_coroutine_threadsafe(self._stop(), self._loop).result(timeout=3)
        except Exception:  # shutting down: nothing more to do for a link that will not close cleanly
            pass

    # ---- the SDK's loop thread ----

    async def _start(self):
        self._wake = asyncio.Event()
        self._stream_ended = False
        self._task = asyncio.create_task(self._supervise())

    async def _stop(self):
        self._closing = True
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)
        await self._close_session()

    def _offer(self, cmd: Command):
        self._pending = cmd  # replaces one not yet pushed: only the newest command matters
        self._wake.set()

    async def _supervise(self):
        """Connect, drive, and reconnect after a drop, until closed."""
        reported, ever = None, False
        while not self._closing:
            try:
                await asyncio.wait_for(self._open(), ATTEMPT_TIMEOUT_S)
                # The first message of a connection is zero: a command from before a drop is never replayed.
                self._pending = None
                await self._push(Command(0.0, 0.0, None, 0))
                with self._cond:
                    if reported is not None:
                        self.log(f"robot link: reconnected to the Duckiebot {self.where}")
                    self._connected, reported, ever = True, None, True
                    self._cond.notify_all()
                await self._drive()
            except asyncio.CancelledError:
                raise
            except Exception as e:
                why = describe(e, self)
                with self._cond:
                    if self._connected:
                        self._down_since = time.monotonic()
                    self._connected, self._down_why = False, why
                    self._cond.notify_all()
                if reported is None:
                    again = "reconnecting" if ever else "retrying"
                    self.log(f"robot link: {why}; {again} (giving up after {self.reconnect_timeout:g} s)")
                    reported = why
            await self._close_session()
            await asyncio.sleep(RETRY_S)

    async def _open(self):
        root = self._connector.context
        self._stream_ended = False
        with self._topic_named(CAMERA_TOPIC):
            # subscribe_once (not the SDK camera driver's subscribe) for its on_finished: a closed stream is a drop
            self._subscription = await root.navigate(self.name, *CAMERA_TOPIC).subscribe_once(
                self._on_camera, None, True, on_finished=self._on_camera_finished)
        with self._topic_named(WHEELS_TOPIC):
            self._publisher = await root.navigate(self.name, *WHEELS_TOPIC).publisher()

    @contextlib.contextmanager
    def _topic_named(self, topic):
        """A 404 while opening `topic` becomes one line naming it: the robot has another name, or lacks it."""
        try:
            yield
        except Exception as e:
            if getattr(e, "status", getattr(e.__cause__, "status", None)) != 404:  # dtps wraps some aiohttp errors
                raise
            path = "/".join((self.name,) + topic)
            raise ConnectionError(f"{self.host}:{self.port} has no topic {path} (is {self.name} the robot's name?)"
                                  ) from None

    async def _drive(self):
        """Push each newest command; stop the wheels when none comes for command_timeout s. Raises on a drop."""
        while True:
            try:
                await asyncio.wait_for(self._wake.wait(), self.command_timeout)
                self._wake.clear()
                cmd, self._pending = self._pending, None
            except asyncio.TimeoutError:
                cmd = None
                last = self._last_sent
                if last is not None and (last.left, last.right) != (0.0, 0.0):
                    self.log(f"robot link: no command for {self.command_timeout:g} s: stopping the wheels")
                    cmd = Command(0.0, 0.0, None, last.seq)
            if self._stream_ended:
                raise ConnectionError("the camera stream closed")
            if cmd is not None:
                await self._push(cmd)

    async def _push(self, cmd: Command):
        txt = None if cmd.frame_stamp is None else {"frame_timestamp": cmd.frame_stamp}
        msg = self._message(header=self._header(timestamp=time.time(), txt=txt), left=cmd.left, right=cmd.right)
        push = asyncio.ensure_future(self._publisher.publish(msg.to_rawdata()))
        pusher = getattr(self._publisher, "task_push", None)  # the websocket task: done means the connection died
        await asyncio.wait({push} | ({pusher} if pusher else set()), timeout=PUSH_TIMEOUT_S,
                           return_when=asyncio.FIRST_COMPLETED)
        if not push.done():
            push.cancel()
            raise ConnectionError("the wheel connection closed" if pusher is not None and pusher.done()
                                  else f"no acknowledgement for a wheel command within {PUSH_TIMEOUT_S:g} s")
        push.result()  # raises when the robot refused it
        self._last_sent = cmd
        with self._cond:
            self._acked = max(self._acked, cmd.seq)
            self._cond.notify_all()

    async def _on_camera(self, rd):
        try:
            msg = rd.get_as_native_object()
            payload, stamp = msg["data"], (msg.get("header") or {}).get("timestamp")
        except Exception as e:  # not a CompressedImage: latest() reports it as a bad frame
            payload, stamp = f"{type(e).__name__}: {e}", None
        with self._cond:
            self._payload, self._stamp, self._seq = payload, stamp, self._seq + 1
            self._cond.notify_all()

    async def _on_camera_finished(self, _finished):
        self._stream_ended = True
        self._wake.set()

    async def _close_session(self):
        sub, pub, self._subscription, self._publisher = self._subscription, self._publisher, None, None
        for closing in ((sub.unsubscribe() if sub else None), (pub.terminate() if pub else None)):
            if closing is not None:
                try:
                    await asyncio.wait_for(closing, PUSH_TIMEOUT_S)
                except (Exception, asyncio.CancelledError):  # a dead connection may not close cleanly
                    pass


def describe(e: BaseException, link: DuckiebotLink) -> str:
    """One line for a failed connection attempt or a drop."""
    if isinstance(e, asyncio.TimeoutError):
        return f"no answer from {link.host}:{link.port} within {ATTEMPT_TIMEOUT_S:g} s"
    if type(e).__name__ in ("ClientConnectorError", "CannotConnectToAnyURL", "ClientConnectorDNSError"):
        return f"cannot connect to {link.host}:{link.port}"
    text = " ".join(str(e).split())[:160]
    return text if isinstance(e, ConnectionError) and text else f"{type(e).__name__}: {text}"


def open_link(spec: str, args, log):
    """The DuckiebotLink for `--source duckiebot:NAME` and nav.run's flags (nav/robot/duckiebot_flags.py);
    SourceError (one line) if it fails."""
    name = spec.partition(":")[2]
    if not name or "/" in name:
        raise SourceError(f"--source {spec!r}: give the robot's name, duckiebot:NAME")
    for flag in ("--reconnect-timeout", "--command-timeout"):
        value = getattr(args, flag[2:].replace("-", "_"))
        if not value > 0:
            raise SourceError(f"{flag} must be positive, got {value}")
    overrides = {field: getattr(args, field) for field in FIELDS}
    kin = (Kinematics.from_file(args.calibration, **overrides) if args.calibration
           else Kinematics.with_overrides(Kinematics(), **overrides))
    host = args.host or f"{name}.local"
    log(f"connecting to the Duckiebot {name} at {host}:{args.port}; {kin}")
    return DuckiebotLink(name, host, args.port, kin, reconnect_timeout=args.reconnect_timeout,
                         command_timeout=args.command_timeout, log=log)
