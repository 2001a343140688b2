"""The closed-loop harness: drive a Policy around a map of sim/maps, lap by lap, and charge its infractions.

    from nav.closedloop import harness
    result = harness.evaluate(policy, scene="lane", outer=2, inner=3)   # any Policy (nav/robot/policy.py)

`python -m nav.evaluate` is its command line; that module's docstring gives the rules (laps, infractions,
recovery, latency) in full.
"""
from __future__ import annotations

import math
import os
import statistics
import time

import numpy as np

from nav.closedloop import infractions as inf
from sim.client import MAPS_DIR, SimClient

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
          delay=False, max_seconds=150.0, observe=None):
    """One episode around the loop in `direction` (+1 outer, -1 inner) until `laps` laps or the time limit.
    -> {'direction', 'laps': [{'lap', 'minor', 'major', 'time', 'mean_abs_dist', 'line_seconds' (time with a
    corner over a line)}], 'completed', 'events' (line excursions carry their 'seconds'),
    'trajectory', 'policy_s', 'sim_step_s', 'hold_frames'}."""
    sim.reset(seed=0)
    start = _clear_start(sim, track, direction, _first_straight(track))
    frame, info, _ = _place(sim, track, direction, start)
    policy.reset()
    policy(frame)  # warm-up: compilation is not latency
    policy.reset()
    progress = inf.Progress(track, direction, track.project(*info["pos"])[0])
    minor = inf.MinorDetector(track, direction, allow_yellow=scene == "obstacles")
    major = inf.MajorDetector(contact_is_minor=scene == "obstacles")
    events, trajectory, lap_rows = [], [[*info["pos"], info["angle"]]], []  # trajectory: [x, z, angle]
    call_s, step_s, holds = [], [], []
    steps, lap_start, abs_dist, n_dist, over_line = 0, 0.0, 0.0, 0, 0  # over_line: frames over a line
    pending = (0.0, 0.0)
    limit_steps = int(max_seconds * frame_rate * laps)

    def lap():  # the lap an event belongs to (before the start line when reversing: the first)
        return min(laps - 1, max(0, progress.laps))

    while progress.laps < laps and steps < limit_steps:
        if observe is not None:
            observe(policy, info)
        t0 = time.perf_counter()
        v, omega, _ = policy(frame)
        call_s.append(time.perf_counter() - t0)
        if not (math.isfinite(v) and math.isfinite(omega)):
            v, omega = 0.0, 0.0  # fail-safe, as the robot loop
        k = latency_frames or max(1, round(statistics.median(call_s[-20:]) * frame_rate))
        holds.append(k)
        command, pending = (pending, (v, omega)) if delay else ((v, omega), pending)
        for _ in range(k):
            t1 = time.perf_counter()
            frame, info = sim.step(*command)
            step_s.append(time.perf_counter() - t1)
            steps += 1
            t = steps / frame_rate
            x, z = info["pos"]
            trajectory.append([round(x, 4), round(z, 4), round(info["angle"], 4)])
            if info["on_road"]:
                progress.update(track.project(x, z)[0])
            if info["on_road"] and (off := _off_centre(track, direction, x, z)) is not None:
                abs_dist, n_dist = abs_dist + abs(off), n_dist + 1
            was_open = minor.open
            if info["on_road"] and minor.update(t, x, z, info["angle"]):
                events.append({"kind": "minor", "reason": "line", "t": t, "x": x, "z": z, "lap": lap()})
            elif was_open is not None and minor.open is None:  # excursion over: how long it lasted
                [e for e in events if e["reason"] == "line"][-1]["seconds"] = round(t - was_open, 2)
            over_line += minor.open is not None
            reason = major.update(t, info, progress.value)
            if reason == "contact":
                events.append({"kind": "minor", "reason": "contact", "t": t, "x": x, "z": z,
                               "lap": lap()})
            elif reason:
                if minor.open is not None:  # this excursion ends in a major: not also a minor
                    minor.cancel()
                    open_minor = [e for e in events if e["kind"] == "minor" and e["reason"] == "line"]
                    open_minor[-1]["cancelled"] = True
                frame, info, pose = _place(sim, track, direction, progress.s + direction * AHEAD)
                progress.update(track.project(*info["pos"])[0])
                events.append({"kind": "major", "reason": reason, "t": t, "x": x, "z": z,
                               "lap": lap(), "recovered_to": list(pose)})
                trajectory += [None, [*info["pos"], info["angle"]]]
                policy.reset()
                major.restart(t, progress.value)
                pending = (0.0, 0.0)
                break
            while len(lap_rows) < min(progress.laps, laps):  # a lap just completed
                lap_rows.append(_lap_row(len(lap_rows), events, t - lap_start, abs_dist, n_dist,
                                         over_line / frame_rate))
                lap_start, abs_dist, n_dist, over_line = t, 0.0, 0, 0
                if minor.open is not None and len(lap_rows) < laps:
                    # an excursion ends at the lap line: still over it, the robot is charged again in the
                    # new lap (else riding the line for whole laps is charged for the first only)
                    [e for e in events if e["reason"] == "line"][-1]["seconds"] = round(t - minor.open, 2)
                    minor.end()
            if progress.laps >= laps:
                break
    if len(lap_rows) < laps and steps:  # time limit: the unfinished lap is reported as such
        lap_rows.append(dict(_lap_row(len(lap_rows), events, steps / frame_rate - lap_start, abs_dist, n_dist,
                                      over_line / frame_rate), unfinished=True))
    return {"direction": "outer" if direction > 0 else "inner", "laps": lap_rows, "target": laps,
            "completed": min(progress.laps, laps), "progress_m": progress.value,
            "minor": sum(r["minor"] for r in lap_rows), "major": sum(r["major"] for r in lap_rows),
            "events": events, "trajectory": trajectory, "steps": steps,
            "policy_s": statistics.median(call_s) if call_s else None,
            "sim_step_s": statistics.median(step_s) if step_s else None,
            "hold_frames": statistics.median(holds) if holds else None}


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


def _first_straight(track) -> float:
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
    """sim/maps/NAME.yaml; ValueError (one line) for a map that is not there."""
    path = os.path.join(MAPS_DIR, name + ".yaml")
    if not os.path.isfile(path):
        known = sorted(f[:-5] for f in os.listdir(MAPS_DIR) if f.endswith(".yaml"))
        raise ValueError(f"unknown map {name!r} (sim/maps has {', '.join(known)})")
    return path


def evaluate(policy, scene="lane", outer=2, inner=3, sim=None, sim_size=(640, 480), frame_rate=30.0,
             latency_frames=None, delay=False, max_seconds=150.0, observe=None, top_down=False,
             map_name=None) -> dict:
    """Drive `outer` outer laps then `inner` inner laps on `map_name` (a map of sim/maps; default: the scene's
    training map, SCENES); pass `sim` (a SimClient on that map) to reuse one. -> {'scene', 'map', 'runs':
    [drive() results], 'top_down' (image, if asked), 'loop_length_m'}. The scene decides the rules (obstacles:
    the yellow line may be crossed, light contact is minor), the map the road and the objects."""
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {sorted(SCENES)}, got {scene!r}")
    map_name = map_name or SCENES[scene]
    track = inf.Track.from_map(map_path(map_name))
    own = sim is None
    if own:
        sim = SimClient(map_name, width=sim_size[0], height=sim_size[1], frame_rate=frame_rate)
    try:
        runs = [drive(sim, policy, track, d, n, scene, frame_rate, latency_frames, delay, max_seconds, observe)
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
             f"{'s/lap':>6s} {'|dist| m':>8s} {'line s':>6s} {'policy ms':>9s} {'hold':>4s}"]
    for r in result["runs"]:
        done = [x for x in r["laps"] if not x.get("unfinished")]
        secs = sum(x["time"] for x in done) / len(done) if done else float("nan")
        dists = [x["mean_abs_dist"] for x in r["laps"] if x["mean_abs_dist"] is not None]
        lines.append(f"{model:16s} {(str(resolution) + 'p') if resolution else '-':>6s} {r['direction']:6s} "
                     f"{r['completed']:>2d}/{r['target']:<2d} {r['minor']:>6d} {r['major']:>6d} {secs:>6.1f} "
                     f"{(sum(dists) / len(dists) if dists else float('nan')):>8.3f} "
                     f"{sum(x.get('line_seconds', 0) for x in r['laps']):>6.1f} "
                     f"{(r['policy_s'] or 0) * 1e3:>9.1f} {r['hold_frames'] or 0:>4.0f}")
    return "\n".join(lines)
