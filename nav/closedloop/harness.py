"""The closed-loop harness: drive a Policy around a map of sim/maps, lap by lap, and charge its infractions.

    from nav.closedloop import harness
    result = harness.evaluate(policy, scene="lane", outer=2, inner=3)   # any Policy (nav/robot/policy.py)

`python -m nav.evaluate` is its command line; that module's docstring gives the rules (laps, infractions,
recovery, latency) in full.
"""
from __future__ import annotations

import dataclasses
import math
import os
import statistics
import time

import numpy as np

from nav.closedloop import aido_metrics
from nav.closedloop import incidents as incident_log
from nav.closedloop import infractions as inf
from sim.client import MAPS_DIR, SimClient, SimError

SCENES = {"lane": "vitjax_loop", "obstacles": "vitjax_obstacles"}  # the maps the training frames come from
HELD_OUT = {"lane": "vitjax_heldout", "obstacles": "vitjax_heldout_obstacles"}  # no training frame comes from these
AHEAD = 0.1  # m: recovery pose ahead of the last on-road position


def _place(sim, track, direction, s):
    """Put the robot on the painted lane centre at arclength s (Track.lane_pose; not the simulator's lane
    curve, which lies 1.5-7 cm towards the yellow line), moving further along while the pose is off the
    road or collides -> (frame, info, pose)."""
    for i in range(10):
        x, z, a = track.lane_pose(s + direction * 0.15 * i, direction)
        frame, info = sim.set_pose(x, z, a)
        if info["on_road"] and not info["collision"]:
            return frame, info, (x, z, a)
    raise SimError(f"no free lane pose found ahead of s = {s:.2f} m")


def drive(sim, policy, track, direction, laps, scene="lane", frame_rate=30.0, latency_frames=None,
          delay=False, max_seconds=150.0, observe=None, recorder=None):
    """One episode around the loop in `direction` (+1 outer, -1 inner) until `laps` laps or the time limit.
    -> {'direction', 'laps': [{'lap', 'minor', 'major', 'time', 'mean_abs_dist', 'line_seconds' (time with a
    corner over a line), 'distance_tiles', 'mean_speed_mps'}], 'completed', 'events' (line excursions carry
    their 'seconds'), 'trajectory', 'policy_s', 'sim_step_s', 'hold_frames', 'aido' (aido_metrics.run_metrics),
    and with a `recorder` (nav/closedloop/incidents.py) 'incidents'}."""
    episode = Episode(sim, policy, track, direction, laps, scene, frame_rate, latency_frames, delay, max_seconds,
                      observe, recorder)
    episode.start()
    while episode.running:
        command, hold = episode.command()
        for held in range(1, hold + 1):
            if episode.step(command):  # a major (the robot was put back) or the last lap done
                break
        episode.held(held / frame_rate)
    return episode.finish()


@dataclasses.dataclass
class LapTally:
    """What the lap under way has gathered: when it started, the summed |distance| from the lane centre over
    the on-road frames, and the frames with a corner over a line."""

    start_t: float = 0.0
    start_m: float = 0.0  # progress along the loop when the lap started
    abs_dist: float = 0.0
    n_dist: int = 0
    over_line: int = 0

    def row(self, index, events, t, progress_m, frame_rate, tile_size) -> dict:
        """The lap's row of drive()'s 'laps', ending at time t with progress_m m of progress, and AIDO's distance
        (tiles) and speed of the lap (nav/closedloop/aido_metrics.py)."""
        row = _lap_row(index, events, t - self.start_t, self.abs_dist, self.n_dist, self.over_line / frame_rate)
        metres = max(0.0, progress_m - self.start_m)
        return dict(row, distance_tiles=round(metres / tile_size, 2),
                    mean_speed_mps=round(metres / (t - self.start_t), 4) if t > self.start_t else None)


class Episode:
    """One drive(): the robot going round `track` in `direction` for `laps` laps, and all it is charged on the way.

    start() puts it on the start line and warms the policy up; command() asks the policy for the next command
    and how many frames it is held (the policy's compute time); step() runs one simulator frame under it and
    checks that frame (progress, distance from the lane centre, lines, majors, laps), calling recover() after a
    major; finish() closes the unfinished lap and returns drive()'s dict."""

    def __init__(self, sim, policy, track, direction, laps, scene="lane", frame_rate=30.0, latency_frames=None,
                 delay=False, max_seconds=150.0, observe=None, recorder=None):
        self.sim, self.policy, self.track, self.direction, self.laps = sim, policy, track, direction, laps
        self.frame_rate, self.latency_frames, self.delay, self.observe = frame_rate, latency_frames, delay, observe
        self.limit_steps = int(max_seconds * frame_rate * laps)
        self.minor = inf.MinorDetector(track, direction, allow_yellow=scene == "obstacles")
        self.major = inf.MajorDetector(contact_is_minor=scene == "obstacles")
        self.progress = self.frame = self.info = None  # set by start()
        self.events, self.trajectory, self.lap_rows = [], [], []  # trajectory: [x, z, angle], None at a recovery
        self.call_s, self.step_s, self.holds = [], [], []  # policy call and simulator step seconds, frames held
        self.steps, self.tally = 0, LapTally()
        self.pending = (0.0, 0.0)  # with delay: the command applied next
        # a driver that reads its pose (observe), not the camera, says so: the simulator skips the camera render
        self.reads_camera = getattr(policy, "reads_camera", True)
        self.recorder = recorder  # incidents.Recorder: the window before each infraction, or None

    def start(self) -> None:
        """Reset the simulator, place the robot on the start line, warm the policy up (compilation is not latency)."""
        self.sim.reset(seed=0)
        start = _clear_start(self.sim, self.track, self.direction, first_straight(self.track))
        self.frame, self.info, _ = _place(self.sim, self.track, self.direction, start)
        self.policy.reset()
        self.policy(self.frame)
        self.policy.reset()
        self.progress = inf.Progress(self.track, self.direction, self.track.project(*self.info["pos"])[0])
        self.trajectory.append([*self.info["pos"], self.info["angle"]])

    @property
    def running(self) -> bool:
        return self.progress.laps < self.laps and self.steps < self.limit_steps

    def command(self):
        """The policy's answer to the newest frame, timed -> (the command to apply, frames to hold it)."""
        if self.observe is not None:
            self.observe(self.policy, self.info)
        t0 = time.perf_counter()
        v, omega, out = self.policy(self.frame)
        self.call_s.append(time.perf_counter() - t0)
        if not (math.isfinite(v) and math.isfinite(omega)):
            v, omega = 0.0, 0.0  # fail-safe, as the robot loop
        hold = self.latency_frames or max(1, round(statistics.median(self.call_s[-20:]) * self.frame_rate))
        self.holds.append(hold)
        command = (v, omega)
        if self.delay:
            command, self.pending = self.pending, (v, omega)
        if self.recorder is not None:
            self.recorder.command(out, command, hold)
        return command, hold

    def held(self, seconds: float) -> None:
        """Tell a policy whose state moves with time (nav/robot/policy.py: `held`) how long its command acted."""
        if hasattr(self.policy, "held"):
            self.policy.held(seconds)

    def step(self, command) -> bool:
        """One simulator frame under `command`, checked. True: stop holding it (a major put the robot back, or
        the last lap is done)."""
        t1 = time.perf_counter()
        self.frame, self.info = self.sim.step(*command) if self.reads_camera else \
            self.sim.step(*command, render=False)
        self.step_s.append(time.perf_counter() - t1)
        self.steps += 1
        t, (x, z) = self.steps / self.frame_rate, self.info["pos"]
        self.trajectory.append([round(x, 4), round(z, 4), round(self.info["angle"], 4)])
        if self.recorder is not None:
            self.recorder.frame(t, self.frame, self.info)
        self._follow_road(x, z)
        self._check_lines(t, x, z)
        reason = self.major.update(t, self.info, self.progress.value)
        if reason == "contact":
            self._charge("minor", "contact", t, x, z)
        elif reason:
            self.recover(reason, t, x, z)
            return True
        self._close_laps(t)
        return self.progress.laps >= self.laps

    def _follow_road(self, x, z) -> None:
        """On the road: progress along it, and the distance from the lane centre."""
        if not self.info["on_road"]:
            return
        self.progress.update(self.track.project(x, z)[0])
        if (off := _off_centre(self.track, self.direction, x, z)) is not None:
            self.tally.abs_dist, self.tally.n_dist = self.tally.abs_dist + abs(off), self.tally.n_dist + 1

    def _check_lines(self, t, x, z) -> None:
        """A line excursion starting is a minor; one ending gets its length in seconds."""
        was_open = self.minor.open
        if self.info["on_road"] and self.minor.update(t, x, z, self.info["angle"]):
            self._charge("minor", "line", t, x, z)
        elif was_open is not None and self.minor.open is None:
            self._last_line()["seconds"] = round(t - was_open, 2)
        self.tally.over_line += self.minor.open is not None

    def recover(self, reason, t, x, z) -> None:
        """A major at (x, z): the open excursion is not also a minor; the robot goes back on the lane centre AHEAD
        m past its last on-road position, the major is charged, the policy, the stuck clock and a delayed
        command start afresh."""
        if self.minor.open is not None:
            self.minor.cancel()
            self._last_line()["cancelled"] = True
        self.frame, self.info, pose = _place(self.sim, self.track, self.direction,
                                             self.progress.s + self.direction * AHEAD)
        self.progress.update(self.track.project(*self.info["pos"])[0])
        self._charge("major", reason, t, x, z, recovered_to=list(pose))
        if self.recorder is not None:
            self.recorder.placed(t)
        self.trajectory += [None, [*self.info["pos"], self.info["angle"]]]
        self.policy.reset()
        self.major.restart(t, self.progress.value)
        self.pending = (0.0, 0.0)

    def _close_laps(self, t) -> None:
        """Each lap just completed gets its row. An excursion ends at the lap line: still over it, the robot is
        charged again in the new lap (else riding the line for whole laps is charged for the first only)."""
        while len(self.lap_rows) < min(self.progress.laps, self.laps):
            end_m = (len(self.lap_rows) + 1) * self.track.length  # the lap line, though the robot may be past it
            self.lap_rows.append(self.tally.row(len(self.lap_rows), self.events, t, end_m, self.frame_rate,
                                                self.track.tile_size))
            self.tally = LapTally(start_t=t, start_m=end_m)
            if self.minor.open is not None and len(self.lap_rows) < self.laps:
                self._last_line()["seconds"] = round(t - self.minor.open, 2)
                self.minor.end()

    def _charge(self, kind, reason, t, x, z, **extra) -> None:
        # the lap an event belongs to (before the start line when reversing: the first)
        lap = min(self.laps - 1, max(0, self.progress.laps))
        self.events.append({"kind": kind, "reason": reason, "t": t, "x": x, "z": z, "lap": lap, **extra})
        if self.recorder is not None:
            self.recorder.charged(self.events[-1], "outer" if self.direction > 0 else "inner")

    def _last_line(self) -> dict:
        return [e for e in self.events if e["reason"] == "line"][-1]

    def finish(self) -> dict:
        """drive()'s result; at the time limit the unfinished lap is reported as such."""
        if len(self.lap_rows) < self.laps and self.steps:
            row = self.tally.row(len(self.lap_rows), self.events, self.steps / self.frame_rate, self.progress.value,
                                 self.frame_rate, self.track.tile_size)
            self.lap_rows.append(dict(row, unfinished=True))
        rows = self.lap_rows
        run = {"direction": "outer" if self.direction > 0 else "inner", "laps": rows, "target": self.laps,
               "completed": min(self.progress.laps, self.laps), "progress_m": self.progress.value,
               "minor": sum(r["minor"] for r in rows), "major": sum(r["major"] for r in rows),
               "events": self.events, "trajectory": self.trajectory, "steps": self.steps,
               "policy_s": _median(self.call_s), "sim_step_s": _median(self.step_s),
               "hold_frames": _median(self.holds)}
        run["aido"] = aido_metrics.run_metrics(run, self.track.tile_size)
        if self.recorder is not None:
            run["incidents"] = self.recorder.incidents
        return run


def _median(values):
    return statistics.median(values) if values else None


def _off_centre(track, direction, x, z):
    """Distance (m, + = right) of the axle point from the painted lane centre: the middle of the yellow
    and white middles of the tile under it (not the simulator's lane curve); None off the road."""
    rc = track.road_coords(x, z)
    if rc is None:
        return None
    u, right, left = rc
    return u - right / 2 if direction > 0 else left / 2 - u


START_CLEAR = 0.6  # m of lane ahead of the start point kept free of obstacles


def _clear_start(sim, track, direction, s) -> float:
    """The start point moved along the lane until no obstacle's collision box (sim.objects()) lies on the
    lane from 0.15 m behind to START_CLEAR m ahead: vitjax_obstacles' first straight has a duckiebot 0.14 m
    in front of the outer start, a crash that no driver could avoid and a human would never set up."""
    objects = getattr(sim, "objects", None)
    boxes = [np.asarray(o["corners"], float) for o in (objects() if objects else []) if o.get("corners")]
    if not boxes:
        return s
    t = np.linspace(0, 1, 8, endpoint=False)[:, None]
    edges = np.concatenate([b[i] + t * (b[(i + 1) % 4] - b[i]) for b in boxes for i in range(4)])
    for _ in range(int(track.length / 0.05)):
        lane = np.array([track.lane_pose(s + direction * d, direction)[:2]
                         for d in np.arange(-0.15, START_CLEAR, 0.02)])
        gap = np.min(np.linalg.norm(lane[:, None] - edges[None], axis=2))
        if gap > 0.075 + 0.05:  # half the simulator's 0.15 m collision width + 5 cm
            return s
        s += direction * 0.05
    return s


def first_straight(track) -> float:
    """Arclength (m) of the middle of the first straight tile of the loop (the start line)."""
    for (i, j, turn) in track.tiles:
        if turn == "straight":
            return track.project((i + 0.5) * track.tile_size, (j + 0.5) * track.tile_size)[0]
    return 0.0


def _lap_row(index, events, seconds, abs_dist, n_dist, line_seconds):
    mine = [e for e in events if e["lap"] == index and not e.get("cancelled")]
    return {"lap": index + 1, "minor": sum(e["kind"] == "minor" for e in mine),
            "major": sum(e["kind"] == "major" for e in mine), "time": round(seconds, 2),
            "mean_abs_dist": round(abs_dist / n_dist, 4) if n_dist else None,
            "line_seconds": round(line_seconds, 2)}


def map_path(name: str) -> str:
    """sim/maps/NAME.yaml, or NAME itself when it is a map file (a random layout's, nav/closedloop/layouts.py);
    ValueError (one line) for a map that is not there."""
    if name.endswith(".yaml") and os.path.isfile(name):
        return name
    path = os.path.join(MAPS_DIR, name + ".yaml")
    if not os.path.isfile(path):
        known = sorted(f[:-5] for f in os.listdir(MAPS_DIR) if f.endswith(".yaml"))
        raise ValueError(f"unknown map {name!r} (sim/maps has {', '.join(known)})")
    return path


def evaluate(policy, scene="lane", outer=2, inner=3, sim=None, sim_size=(640, 480), frame_rate=30.0,
             latency_frames=None, delay=False, max_seconds=150.0, observe=None, top_down=False,
             map_name=None, domain_rand=False, distortion=False, incidents=False) -> dict:
    """Drive `outer` outer laps then `inner` inner laps on `map_name` (a map of sim/maps, or a map file such as a
    random layout's; default: the scene's training map, SCENES); pass `sim` (a SimClient on that map) to reuse
    one, else one is opened with the simulator's randomised lighting and textures (domain_rand) and fisheye
    camera (distortion) as asked; incidents=True records the window before each infraction (each run's
    'incidents', nav/closedloop/incidents.py). -> {'scene', 'map', 'runs': [drive() results], 'top_down' (image,
    if asked), 'loop_length_m'}. The scene decides the rules (obstacles: the yellow line may be crossed, light
    contact is minor), the map the road and the objects."""
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {sorted(SCENES)}, got {scene!r}")
    map_name = map_name or SCENES[scene]
    track = inf.Track.from_map(map_path(map_name))
    own = sim is None
    if own:
        sim = SimClient(map_name, width=sim_size[0], height=sim_size[1], frame_rate=frame_rate,
                        domain_rand=domain_rand, distortion=distortion)
    try:
        runs = [drive(sim, policy, track, d, n, scene, frame_rate, latency_frames, delay, max_seconds, observe,
                      incident_log.Recorder(frame_rate, sim) if incidents else None)
                for d, n in ((+1, outer), (-1, inner)) if n > 0]
        image = sim.top_down() if top_down else None
    finally:
        if own:
            sim.close()
    return {"scene": scene, "map": map_name, "loop_length_m": round(track.length, 3), "runs": runs,
            "grid": list(track.grid), "tile_size": track.tile_size, "top_down": image}


def table(result: dict, model: str, resolution) -> str:
    """A Table II / III style summary: one row per direction."""
    lines = [f"{'Model':16s} {'Input':>6s} {'Loop':6s} {'Laps':>5s} {'Minor':>6s} {'Major':>6s} "
             f"{'s/lap':>6s} {'m/s':>5s} {'|dist| m':>8s} {'line s':>6s} {'policy ms':>9s} {'hold':>4s}"]
    for r in result["runs"]:
        done = [x for x in r["laps"] if not x.get("unfinished")]
        secs = sum(x["time"] for x in done) / len(done) if done else float("nan")
        dists = [x["mean_abs_dist"] for x in r["laps"] if x["mean_abs_dist"] is not None]
        speed = aido_metrics.run_metrics(r, result["tile_size"])["mean_speed_mps"]
        lines.append(f"{model:16s} {(str(resolution) + 'p') if resolution else '-':>6s} {r['direction']:6s} "
                     f"{r['completed']:>2d}/{r['target']:<2d} {r['minor']:>6d} {r['major']:>6d} {secs:>6.1f} "
                     f"{speed if speed is not None else float('nan'):>5.3f} "
                     f"{(sum(dists) / len(dists) if dists else float('nan')):>8.3f} "
                     f"{sum(x.get('line_seconds', 0) for x in r['laps']):>6.1f} "
                     f"{(r['policy_s'] or 0) * 1e3:>9.1f} {r['hold_frames'] or 0:>4.0f}")
    return "\n".join(lines)
