"""Where frames come from and where wheel commands go.

A source has `latest(timeout) -> (H, W, 3) uint8 RGB frame or None` (None: nothing new within `timeout`
seconds), `finished` (no frame will ever come again: end of a file or folder) and `close()`. A sink has
`send(v, omega)`. The robot loop only ever uses the newest frame.

    open_source("sim:vitjax_loop")   the Duckietown simulator; it is also the sink (commands step the sim)
    open_source("drive.mp4")         a video file, played at its own frame rate (frames the loop is too
                                     slow for are skipped, as a live camera would)
    open_source("0")                 camera index 0 (OpenCV), read by a thread that keeps the newest frame
    open_source("frames/")           a folder of images, in name order, one per loop tick

A Duckiebot (`--source duckiebot:NAME`) is source and sink too: nav/robot/duckiebot.py. A live source may set `fault`
(why `latest` gave None, when it knows more than "nothing new") and raises SourceLost when it is gone for good.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from vitjax import nav

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp"}


class SourceError(ValueError):
    """A source that cannot be opened. One line."""


class SourceLost(RuntimeError):
    """A live source gone for good while driving (a robot unreachable past its reconnect timeout). One line."""


FFMPEG_QUIET = "-8"  # AV_LOG_QUIET: OpenCV reads OPENCV_FFMPEG_LOGLEVEL once, when its ffmpeg backend starts


class CaptureSource:
    """An OpenCV VideoCapture (camera index or video file) read on a thread; only the newest frame is kept.

    ffmpeg's own log is silenced (OPENCV_FFMPEG_LOGLEVEL, unless the user set it): it prints lines such as
    "[mov,mp4,m4a,3gp,3g2,mj2 @ 0x55...] moov atom not found" that name no file, some from its decoding threads
    after a read has returned; a video that does not open is this class's one-line SourceError."""

    def __init__(self, target, realtime_file: bool):
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", FFMPEG_QUIET)
        self.cap = cv2.VideoCapture(target)
        if not self.cap.isOpened():
            what = "a camera that does not open" if isinstance(target, int) else \
                "not a video OpenCV can read (damaged, or a format it has no decoder for)"
            raise SourceError(f"cannot open video source {target!r}: {what}")
        fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.period = 1.0 / fps if realtime_file and fps and fps > 0 else 0.0  # files play in real time
        self.finished = False
        self._frame, self._seq, self._taken = None, 0, 0
        self._cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._reader, daemon=True)
        self._thread.start()

    def _reader(self):
        next_t = time.monotonic()
        while not self._stop:
            ok, bgr = self.cap.read()
            if not ok:
                break
            if self.period:
                next_t += self.period
                time.sleep(max(0.0, next_t - time.monotonic()))
            with self._cond:
                self._frame, self._seq = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self._seq + 1
                self._cond.notify_all()
        with self._cond:
            self.finished = True
            self._cond.notify_all()

    def latest(self, timeout: float):
        with self._cond:
            self._cond.wait_for(lambda: self._seq > self._taken or self.finished, timeout)
            if self._seq > self._taken:
                self._taken = self._seq
                return self._frame
            return None

    @property
    def exhausted(self) -> bool:
        with self._cond:
            return self.finished and self._seq == self._taken

    def close(self):
        self._stop = True
        self._thread.join(timeout=2.0)
        self.cap.release()


class FolderSource:
    """The images of a folder in name order, one per call. A file that is not a whole image (a truncated JPEG,
    which OpenCV would fill with grey) gives None with `fault` naming it: the loop stops the wheels, as for a
    lost camera, and goes on with the next file."""

    def __init__(self, folder: Path):
        self.paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise SourceError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in {folder}")
        self._next = 0
        self.fault: str | None = None

    @property
    def exhausted(self) -> bool:  # not while a bad last file's fault is still to be reported
        return self._next >= len(self.paths) and self.fault is None

    def latest(self, timeout: float):
        self.fault = None
        if self._next >= len(self.paths):
            return None
        path = self.paths[self._next]
        self._next += 1
        try:
            return read_frame(path)
        except ValueError as e:
            self.fault = f"bad frame: {e}"
            return None

    def close(self):
        pass


class SimDrive:
    """The simulator as source and sink: `send` steps the simulation, `latest` returns the resulting view."""

    exhausted = False

    def __init__(self, map_name: str, width: int = 640, height: int = 480, seed: int = 0):
        from sim.client import SimClient

        self.sim = SimClient(map_name=map_name, width=width, height=height, seed=seed)
        self._frame = self.sim.reset(seed=seed)
        self.info: dict = {}

    def latest(self, timeout: float):
        frame, self._frame = self._frame, None
        return frame

    def send(self, v: float, omega: float):
        self._frame, self.info = self.sim.step(v, omega)

    def close(self):
        self.sim.close()


class CommandLog:
    """A sink for when no robot is attached: one JSON line per command, to a file or stdout."""

    def __init__(self, path: Path | None):
        self._f = open(path, "w") if path else sys.stdout
        self._t0 = time.monotonic()

    def send(self, v: float, omega: float):
        self._f.write(json.dumps({"t": round(time.monotonic() - self._t0, 4), "v": v, "omega": omega}) + "\n")
        self._f.flush()

    def close(self):
        if self._f is not sys.stdout:
            self._f.close()


class AlsoLogged:
    """A sink whose commands are also written to a CommandLog; closing it closes the log only (the sink is the
    source, closed by its owner)."""

    def __init__(self, sink, log: CommandLog):
        self.sink, self.log = sink, log

    def send(self, v: float, omega: float):
        self.sink.send(v, omega)
        self.log.send(v, omega)

    def close(self):
        self.log.close()


def open_source(spec: str):
    """A source from a command-line spec (see the module docstring)."""
    if spec.startswith("sim"):
        map_name = spec.partition(":")[2] or "vitjax_loop"
        return SimDrive(map_name)
    if spec.isdigit():
        return CaptureSource(int(spec), realtime_file=False)
    path = Path(spec)
    if path.is_dir():
        return FolderSource(path)
    if path.is_file():
        return CaptureSource(str(path), realtime_file=True)
    raise SourceError(f"--source {spec!r} is not sim[:MAP], a camera index, a video file or a folder of images")


def _jpeg_complete(data: bytes) -> bool:
    """Whether a JPEG's bytes hold its end-of-image marker (FF D9) after the image's first scan. The header
    segments are walked by their lengths (an EXIF thumbnail, with an FF D9 of its own, is skipped whole); the
    entropy-coded data never holds FF D9 (an FF there is followed by 00 or a restart marker), so the first FF D9
    after the first top-level start-of-scan is the image's end. Bytes after it (camera padding) are allowed."""
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xFF:  # a fill byte before a marker
            i += 1
        elif marker == 0xDA:  # start of scan
            return data.find(b"\xff\xd9", i + 2) != -1
        elif 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            i += 2
        else:
            i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return False


def _truncated(data: bytes) -> str | None:
    """Why an image file's bytes stop before its image does, or None. OpenCV decodes a truncated JPEG into a
    grey-filled frame and libjpeg prints a warning line on stderr; a truncated PNG gives libpng error lines."""
    if data[:3] == b"\xff\xd8\xff" and not _jpeg_complete(data):
        return "truncated JPEG: no end-of-image marker (FF D9) after its image data"
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data.rfind(b"IEND\xaeB`\x82") == -1:
        return "truncated PNG: no IEND chunk"
    if data[:2] == b"BM" and len(data) >= 6 and len(data) < int.from_bytes(data[2:6], "little"):
        return f"truncated BMP: {len(data)} of its {int.from_bytes(data[2:6], 'little')} bytes"
    return None


def read_frame(path) -> np.ndarray:
    """One image file -> (H, W, 3) uint8 RGB; ValueError (one line, naming the file) if it is not a whole image.
    The bytes are checked for truncation before OpenCV decodes them (cv2.imdecode), so nothing of a codec's own
    reaches stderr."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ValueError(f"cannot read an image from {path}: {e.strerror or e}") from None
    why = "empty file" if not data else _truncated(data)
    if why is None:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            why = "not an image OpenCV can decode"
    if why:
        raise ValueError(f"cannot read an image from {path}: {why}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def stream_frame_problem(frame, expected_shape) -> str | None:
    """Why a frame of a stream must not be driven on (nav.frame_problem, and the stream's own shape), or None."""
    if not isinstance(frame, np.ndarray):
        return f"frame of type {type(frame).__name__} is not a numpy array"
    if frame.ndim == 3 and expected_shape is not None and frame.shape != expected_shape:
        return f"frame shape {frame.shape} differs from the stream's {expected_shape}"
    if frame.ndim == 3 and frame.dtype != np.uint8 and not np.isfinite(frame).all():
        return "frame contains NaN or Inf"
    return nav.frame_problem(frame)  # the contract of vitjax.nav.step
