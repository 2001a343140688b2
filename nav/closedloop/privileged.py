"""The privileged driver: it knows its true pose and follows the centre of the PAINTED lane (the yardstick
of nav/evaluate.py, not a competitor: a harness that charges this driver is miscalibrated).

    from nav.closedloop.privileged import PrivilegedPolicy, observe
    policy = PrivilegedPolicy(track, obstacles=sim.objects(), offset=0.0)   # track: infractions.Track
    result = evaluate(policy, "lane", sim=sim, observe=observe)            # the pose arrives via observe
    v, omega, out = policy(frame)                                           # the frame itself is ignored

It speaks nav/robot/policy.py's interface. Per call it reads the simulator's pose, speed and clock (info from
nav.evaluate's `observe` hook), never the camera and never the simulator's own lane curve (which lies 1.5-7 cm
towards the yellow line, see nav/closedloop/infractions.py).

Reference: the painted lane centre of the direction it finds itself driving (Track.centre_line), moved
`offset` m to the right (+, towards the white line) or left (-, towards the yellow); with obstacles (the
simulator's collision boxes) a box in its lane is passed in the other lane, with raised-cosine lane changes
of LANE_CHANGE m before and after.

Control, from the simulator's dynamics (gym-duckietown 6.1.34: DuckietownEnv's [v, omega] -> wheel duty
-> duckietown_world's DB18 model, a 0.15 s command delay, then yaw rate w' = 4 (0.4455 omega - w) and
speed u' = 5 (0.699 v - u)): the pose is predicted PREDICT_S ahead along the current arc (the delay);
the yaw rate asked for is u * kappa + u * (k_y * e_y + k_h * sin e_h) (the kinematic tracking law of
Kanayama et al., e = pose error against the nearest reference point), with the reference curvature
kappa read u * PREVIEW_S further along (the yaw rate's first-order lag: the turn starts before the
curve does, which a feed-forward switched at the tile edges cannot); then `lead` * (rate - w) is added
to push through that lag, and omega = rate / 0.4455. Gains k_y 60 /m^2, k_h 15 /m: on vitjax_loop one
lap each way keeps every body corner >= 3.6 cm from a line (3.0 cm is all that perfect tracking of the
centre leaves on the tight inside curves, where the rear corners swing out).
"""
from __future__ import annotations

import math

import numpy as np

from nav.closedloop import infractions as inf
from vitjax.ground_control import SIM_SPEED_GAIN, SIM_YAW_GAIN  # ground speed per unit v, yaw rate per omega

PREDICT_S = 0.15  # s: the simulator's command delay (duckietown_world ApplyDelay)
PREVIEW_S = 0.25  # s: the yaw rate's time constant (1 / 4)
LANE_CHANGE = 0.6  # m of progress for a lane change around an obstacle
CLEARANCE = 0.05  # m between the robot's collision box and an obstacle's that counts as "in the way"


class PrivilegedPolicy:
    name = "privileged"
    reads_camera = False  # the harness steps the simulator without rendering the camera (sim/client.py step)

    def __init__(self, track: inf.Track, offset: float = 0.0, v: float = 0.22, obstacles=(),
                 k_y: float = 60.0, k_h: float = 15.0, lead: float = 0.5, step: float = 0.01):
        self.track, self.offset, self.v = track, float(offset), float(v)
        self.k_y, self.k_h, self.lead, self.step = k_y, k_h, lead, step
        self.obstacles = [np.asarray(o["corners"], float) for o in obstacles
                          if o.get("static", True) and len(o.get("corners", ())) == 4]
        self._paths = {}
        self.reset()

    # ---- interface ---------------------------------------------------------------------------------
    def reset(self) -> None:
        self.info, self.direction, self.index, self.last = None, None, None, None

    def observe(self, info: dict) -> None:
        self.info = info

    def __call__(self, frame=None):
        info = self.info
        if not info or info.get("pos") is None:
            return self.v, 0.0, {}
        x, z = info["pos"]
        a, t, u = info["angle"], info.get("time", 0.0), max(info.get("speed", 0.0), 0.0)
        if self.direction is None:  # which way round: heading against the road axis here
            s, _ = self.track.project(x, z)
            ax = self.track.lane_pose(s, +1)[2]
            self.direction = +1 if math.cos(a - ax) >= 0 else -1
        w = 0.0
        if self.last is not None and t > self.last[0]:
            w = _wrap(a - self.last[1]) / (t - self.last[0])
        self.last = (t, a)
        path = self.path(self.direction)
        # where the robot will be when this command starts to act: along the current arc
        dt = PREDICT_S
        if abs(w) > 1e-6:
            xp = x + u / w * (math.sin(a + w * dt) - math.sin(a))
            zp = z + u / w * (math.cos(a + w * dt) - math.cos(a))
        else:
            xp, zp = x + u * dt * math.cos(a), z - u * dt * math.sin(a)
        ap = a + w * dt
        k = self._nearest(path, xp, zp)
        p, h = path["points"][k], path["heading"][k]
        # errors in the reference frame: e_y > 0 = reference to the robot's left, e_h > 0 = it turns left
        dx, dz = p[0] - xp, p[1] - zp
        e_y = -math.sin(ap) * dx - math.cos(ap) * dz
        e_h = _wrap(h - ap)
        ahead = int(round(max(u, 0.05) * PREVIEW_S / self.step))
        kappa = path["curvature"][(k + ahead) % len(path["curvature"])]
        speed = max(u, SIM_SPEED_GAIN * self.v * 0.5)  # from rest, steer for the speed it is reaching
        rate = speed * kappa + speed * (self.k_y * e_y + self.k_h * math.sin(e_h))
        rate = rate + self.lead * (rate - w)  # push through the yaw rate's lag
        omega = float(np.clip(rate / SIM_YAW_GAIN, -8.0, 8.0))
        return self.v, omega, {"e_y": e_y, "e_h": e_h, "kappa": float(kappa), "index": k}

    # ---- reference ---------------------------------------------------------------------------------
    def path(self, direction: int) -> dict:
        """The reference of `direction` every `step` m of axis arclength, in driving order: {'points',
        'heading', 'curvature' (smoothed over +-5 cm), 'lam' (0 own lane .. 1 other lane)}."""
        if direction not in self._paths:
            tr = self.track
            s = np.arange(0.0, tr.length, self.step)
            if direction < 0:
                s = s[::-1]
            own = np.array([tr.lane_pose(v, direction)[:2] for v in s])
            other = np.array([tr.lane_pose(v, -direction)[:2] for v in s])
            lam = self._passes(s, own, direction)
            pts = (1 - lam)[:, None] * own + lam[:, None] * other
            seg = np.roll(pts, -1, axis=0) - pts
            heading = np.arctan2(-seg[:, 1], seg[:, 0])
            if self.offset:
                normal = np.stack([np.sin(heading), np.cos(heading)], axis=1)  # right of the heading
                normal = normal + np.roll(normal, 1, axis=0)  # at the vertex: between its two segments
                normal /= np.linalg.norm(normal, axis=1, keepdims=True)
                pts = pts + self.offset * normal
                seg = np.roll(pts, -1, axis=0) - pts
                heading = np.arctan2(-seg[:, 1], seg[:, 0])
            seglen = np.linalg.norm(seg, axis=1)
            turn = _wrap_array(heading - np.roll(heading, 1))
            curvature = turn / np.maximum(0.5 * (seglen + np.roll(seglen, 1)), 1e-6)
            half = max(1, int(round(0.05 / self.step)))
            kernel = np.hanning(2 * half + 3)[1:-1]
            kernel /= kernel.sum()
            curvature = sum(c * np.roll(curvature, half - j) for j, c in enumerate(kernel))
            self._paths[direction] = {"points": pts, "heading": heading, "curvature": curvature, "lam": lam}
        return self._paths[direction]

    def _passes(self, s, own, direction):
        """lam(s): 1 where an obstacle box blocks the own lane (robot body passing it), raised-cosine
        ramps of LANE_CHANGE m before and after; 0 elsewhere. Distances run round the loop (a ramp may
        cross the path's first point)."""
        lam = np.zeros(len(s))
        if not self.obstacles:
            return lam
        steps = np.linalg.norm(np.roll(own, -1, axis=0) - own, axis=1)
        progress, loop = np.concatenate([[0.0], np.cumsum(steps)[:-1]]), float(steps.sum())
        half_width = 0.5 * 0.15 + CLEARANCE  # the simulator's collision box is 0.15 m wide
        for box in self.obstacles:
            # the own-lane stretch whose centre passes within half_width of the box
            d = np.min([np.linalg.norm(own - c, axis=1) for c in _densify(box)], axis=0)
            idx = np.nonzero(d < half_width + 0.01)[0]
            if not len(idx):
                continue
            rel = (progress - progress[idx[0]] + loop / 2) % loop - loop / 2  # signed, round the loop
            # axle positions at which the body (0.066 m ahead of the axle, 0.114 behind) is beside it
            lo, hi = rel[idx].min() - 0.066 - CLEARANCE, rel[idx].max() + 0.114 + CLEARANCE
            ramp_in = np.clip((rel - (lo - LANE_CHANGE)) / LANE_CHANGE, 0, 1)
            ramp_out = np.clip(((hi + LANE_CHANGE) - rel) / LANE_CHANGE, 0, 1)
            lam = np.maximum(lam, 0.5 - 0.5 * np.cos(math.pi * np.minimum(ramp_in, ramp_out)))
        return lam

    def _nearest(self, path, x, z) -> int:
        pts = path["points"]
        n = len(pts)
        if self.index is None:
            k = int(np.argmin(np.hypot(pts[:, 0] - x, pts[:, 1] - z)))
        else:  # search a window around the last match (hairpins bring other stretches close)
            window = (self.index + np.arange(-20, 60)) % n
            k = int(window[np.argmin(np.hypot(pts[window, 0] - x, pts[window, 1] - z))])
        self.index = k
        return k


def observe(policy, info) -> None:
    """nav.evaluate's observe hook: hands the simulator's info to a policy that takes it."""
    if hasattr(policy, "observe"):
        policy.observe(info)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _wrap_array(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _densify(box: np.ndarray, n: int = 6) -> np.ndarray:
    """Points along the edges of a (4, 2) box."""
    t = np.linspace(0, 1, n, endpoint=False)[:, None]
    return np.concatenate([box[i] + t * (box[(i + 1) % 4] - box[i]) for i in range(4)])
