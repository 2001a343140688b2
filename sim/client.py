"""Client for the Duckietown simulator server, used from the MAIN venv (numpy only, no gym).

    from sim.client import SimClient
    with SimClient(map_name="vitjax_loop", width=640, height=480) as sim:
        frame = sim.reset(seed=0)                 # (H, W, 3) uint8 RGB
        frame, info = sim.step(0.2, 0.0)          # DuckietownEnv [v, omega] (+ omega turns left)
        labels = sim.labels()                     # (H, W) uint8, classes of CLASSES below
        frame, info = sim.set_pose(x, z, angle)   # teleport (metres, radians; see server.py)

The server runs in the simulator's own venv (`bash sim/setup.sh` creates it; VITJAX_SIM_VENV overrides
its path) under its own Xvfb. Every failure is a `SimError` with a one-line message. The server lives in its
own process group, which close() (also via `with`, atexit and garbage collection) kills; the server itself
exits when its stdin closes or its parent disappears, so no process outlives the client.
"""
from __future__ import annotations

import os
import re
import select
import signal
import subprocess
import tempfile
import time
import weakref

import numpy as np

from sim import protocol
from vitjax.classes import CLASS_NAMES

CLASSES = list(CLASS_NAMES)  # the server (sim venv, no vitjax) keeps its own copy in labelpass.py
HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
MAPS_DIR = os.path.join(HERE, "maps")
INFO_KEYS = ("pos", "angle", "lane", "on_road", "collision", "done", "done_code", "step", "time",
             "speed", "tile")


class SimError(RuntimeError):
    """Anything that went wrong in or with the simulator, as one line."""


def venv_python() -> str:
    """Path of the simulator venv's python; SimError if the venv is missing."""
    venv = os.environ.get("VITJAX_SIM_VENV", os.path.join(REPO, ".simvenv"))
    py = os.path.join(venv, "bin", "python")
    if not os.access(py, os.X_OK):
        raise SimError(f"simulator venv missing ({venv}): run `bash sim/setup.sh`")
    return py


def available() -> bool:
    try:
        venv_python()
        return True
    except SimError:
        return False


class SimClient:
    """One simulator process. Arguments are validated here first so bad ones fail fast."""

    def __init__(self, map_name: str = "vitjax_loop", width: int = 640, height: int = 480,
                 domain_rand: bool = False, seed: int = 0, max_steps: int = 100000,
                 frame_rate: float = 30.0, timeout: float = 120.0, distortion: bool = False):
        for key, val in (("width", width), ("height", height)):
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or not 16 <= val <= 2048:
                raise SimError(f"bad {key} {val!r}: need an int in 16..2048")
        if not isinstance(map_name, str) or not map_name:
            raise SimError(f"bad map_name {map_name!r}")
        self.timeout = float(timeout)
        self._proc = None
        py = venv_python()
        # Server stderr (the simulator's chatter) goes to an already-unlinked temp file: nothing to
        # clean up even if this process is SIGKILLed; read back with pread for error messages.
        self._log = tempfile.TemporaryFile(prefix="vitjax-sim-", suffix=".log")
        self._buf = bytearray()
        # New session = own process group (killed as a whole on close); stderr to a log file so a
        # chatty simulator can never fill a pipe and block.
        self._proc = subprocess.Popen([py, os.path.join(HERE, "server.py")], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=self._log, start_new_session=True,
                                      cwd=tempfile.gettempdir())
        # Runs on close(), on garbage collection and at interpreter exit (finalize's atexit=True).
        self._finalizer = weakref.finalize(self, _kill, self._proc, self._log)
        try:
            self._recv(timeout=60.0)  # "hello": Xvfb and gym_duckietown are up
            self.meta = self._call("open", map=map_name, width=int(width), height=int(height),
                                   domain_rand=bool(domain_rand), seed=int(seed),
                                   max_steps=int(max_steps), frame_rate=float(frame_rate),
                                   distortion=bool(distortion))[0]["meta"]
        except BaseException:
            self.close()
            raise
        self.width, self.height = int(width), int(height)

    # ---- public API --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, pose: tuple[float, float, float] | None = None) -> np.ndarray:
        """New episode (random start unless the map or `pose` = (x, z, angle) fixes it) -> frame."""
        args = {"seed": None if seed is None else int(seed)}
        if pose is not None:
            args["pose"] = dict(zip(("x", "z", "angle"), map(float, pose)))
        header, arrays = self._call("reset", **args)
        self.last_info = header["info"]
        return arrays["frame"]

    def step(self, v: float, omega: float, render: bool = True) -> tuple[np.ndarray | None, dict]:
        """One control period (1/frame_rate s) with DuckietownEnv's command [v, omega]; render=False skips the
        camera (frame None): the same physics for a driver that reads only its pose.

        Measured on this simulator: ground speed = 0.70 v m/s, yaw rate = 0.44 omega rad/s (after
        the 0.15 s actuator delay). The episode does not stop at info["done"]; call reset()."""
        if render:
            header, arrays = self._call("step", v=float(v), omega=float(omega))
            return arrays["frame"], header["info"]
        header, _ = self._call("step", v=float(v), omega=float(omega), render=False)
        return None, header["info"]

    def labels(self) -> np.ndarray:
        """(H, W) uint8 class map of the current view."""
        return self._call("labels")[1]["labels"]

    def set_pose(self, x: float, z: float, angle: float) -> tuple[np.ndarray, dict]:
        return self._frame_info("set_pose", x=float(x), z=float(z), angle=float(angle))

    def sample_pose(self, seed: int, max_offset: float = 0.05, max_heading: float = 0.3):
        """Random pose near the right-lane centre (|offset| <= max_offset m, |heading err| <= rad)."""
        return self._frame_info("sample_pose", seed=int(seed), max_offset=float(max_offset),
                                max_heading=float(max_heading))

    def sample_approach(self, seed: int, min_before: float = 0.25, max_before: float = 1.2, max_offset: float = 0.3,
                        max_heading: float = 0.4):
        """Random pose on a lane min_before..max_before m before a road object, up to max_offset m towards the
        other lane (the states of a pass) -> (frame, info); SimError on a map without road objects."""
        return self._frame_info("sample_approach", seed=int(seed), min_before=float(min_before),
                                max_before=float(max_before), max_offset=float(max_offset),
                                max_heading=float(max_heading))

    def dress_objects(self, seed: int | None, scale: float = 0.25, tint: float = 0.35) -> list[dict]:
        """Every object drawn at a random size and colour (render and labels; collisions unchanged), drawn from
        `seed`; None: the map's own again -> objects."""
        return self._call("dress_objects", seed=None if seed is None else int(seed), scale=float(scale),
                          tint=float(tint))[0]["objects"]

    def render(self, segment: bool = False) -> np.ndarray:
        return self._call("render", segment=bool(segment))[1]["frame"]

    def top_down(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """The whole map from straight above, (height, width, 3) RGB (default 800x600; keep 4:3 so that
        nav/closedloop/trajectory_plot.world_to_pixel holds: the map fits half the image height)."""
        size = {} if width is None else {"width": int(width), "height": int(height or width * 3 // 4)}
        return self._call("top_down", **size)[1]["frame"]

    def objects(self) -> list[dict]:
        return self._call("objects")[0]["objects"]

    def set_object(self, index: int, **kw) -> list[dict]:
        """Change visible / x / z / angle of map object `index` (render only; collisions stay)."""
        return self._call("set_object", index=int(index), **kw)[0]["objects"]

    def describe(self) -> dict:
        """Refresh and return self.meta (map, tiles, objects, camera). With domain_rand the camera
        height/tilt/fov change on every reset, so call this after reset before projecting points."""
        self.meta = self._call("meta")[0]["meta"]
        return self.meta

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def close(self) -> None:
        """Ask the server to stop, then kill its process group whatever happened. Idempotent."""
        proc = self._proc
        if proc is None:
            return
        self._proc = None
        try:
            if proc.poll() is None:
                proc.stdin.write(protocol.encode({"cmd": "close"}))
                proc.stdin.flush()
                proc.wait(timeout=3.0)
        except (OSError, subprocess.TimeoutExpired, ValueError):
            pass
        self._finalizer()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- transport ---------------------------------------------------------------------------------
    def _frame_info(self, cmd, **args):
        header, arrays = self._call(cmd, **args)
        return arrays["frame"], header["info"]

    def _call(self, cmd, **args):
        if self._proc is None:
            raise SimError("simulator is closed")
        try:
            self._proc.stdin.write(protocol.encode(dict(args, cmd=cmd)))
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            self._dead()
        header, arrays = self._recv(self.timeout)
        if not header.get("ok"):
            raise SimError(f"simulator {cmd}: {header.get('error', 'failed')}")
        return header, arrays

    def _recv(self, timeout):
        deadline = time.monotonic() + timeout
        try:
            header, arrays = protocol.decode(lambda n: self._read_exact(n, deadline, timeout))
        except ValueError as e:  # bad JSON / out of sync: the stream cannot be trusted any more
            self.close()
            raise SimError(f"simulator protocol error: {e}") from None
        if header.get("fatal"):
            raise SimError(f"simulator failed to start: {header.get('error')}")
        return header, arrays

    def _read_exact(self, n, deadline, timeout):
        """Read n bytes from the server, in 0.1 s slices so a dead server is noticed at once."""
        fd = self._proc.stdout.fileno()
        while len(self._buf) < n:
            if time.monotonic() > deadline:
                self.close()
                raise SimError(f"simulator did not answer within {timeout:.0f} s")
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                chunk = os.read(fd, max(1 << 20, n - len(self._buf)))
                if not chunk:
                    self._dead()
                self._buf += chunk
            elif self._proc.poll() is not None:
                self._dead()
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def _dead(self):
        code = None
        if self._proc is not None:
            try:
                code = self._proc.wait(timeout=0.3)  # EOF usually arrives just before the exit status
            except subprocess.TimeoutExpired:
                pass
        how = f"killed by {signal.Signals(-code).name}" if code and code < 0 else f"exit code {code}"
        tail = "" if code and code < 0 else _log_tail(self._log)  # a killed server has no last words
        self.close()
        raise SimError(f"simulator server died ({how})" + (f"; log tail: {tail}" if tail else ""))


def _log_tail(log, n=300) -> str:
    try:
        size = os.fstat(log.fileno()).st_size
        raw = os.pread(log.fileno(), n, max(0, size - n))  # pread: the server's offset is untouched
        text = re.sub(r"\x1b\[[0-9;]*m", "", raw.decode(errors="replace"))  # drop colour codes
        return " ".join(text.split())[-n:]
    except (OSError, ValueError):
        return ""


def _kill(proc: subprocess.Popen, log) -> None:
    """SIGKILL the server's whole process group (server + Xvfb), reap it, close the log."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        pass
    for f in (proc.stdin, proc.stdout, log):
        try:
            f.close()
        except OSError:
            pass
