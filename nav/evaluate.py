"""Closed-loop evaluation in the simulator: laps, minor and major infractions (the paper's Tables II and III).

    python -m nav.evaluate --run runs/sim --scene lane --laps 5 --resolution 240 --json eval.json --plot eval.png
    python -m nav.evaluate --run runs/sim --scene obstacles --map vitjax_heldout_obstacles [--compute-dtype float32]
    python -m nav.evaluate --baseline hsv --scene lane --laps 5 [--resolution 480] [--sim-resolution 640x480]
                           [--latency-frames N] [--delay] [--max-seconds 150] [--ranges dt-core|sim]
    python -m nav.evaluate --baseline dt-core --scene lane --laps 5 [--resolution 120]   # dt-core's lane follower
    python -m nav.evaluate --baseline dt-core-agent --scene lane --laps 5 --max-seconds 300   # its sim parameters
    python -m nav.evaluate --baseline privileged --scene lane --laps 5 [--offset 0.07]   # the yardstick

Scenes: lane -> sim/maps/vitjax_loop.yaml, obstacles -> vitjax_obstacles.yaml, the maps the training frames
come from; --map picks another (held out: vitjax_heldout, vitjax_heldout_obstacles; the scene still sets the
rules). A --run model drives in bf16 where that is fast (--compute-dtype auto). --laps N drives N // 2
outer laps then the rest inner (5 = the paper's 2 outer + 3 inner), one episode per direction, each started
on the painted lane centre of the loop's first straight tile (moved along while an obstacle is within 0.6 m
ahead); --outer/--inner set them directly. A lap is one loop length of progress along the road axis
(nav/infractions.py: Track, Progress).

Infractions (nav/infractions.py): minor = a footprint corner passes the middle of the white or yellow
line, once per excursion, an excursion ending at the lap line at the latest (obstacles: yellow allowed,
light contact with an obstacle is minor); major =
off the road, collision, or stuck (no new progress for 4 s). After a major the harness puts the robot back
on the painted lane centre 0.1 m ahead of its last on-road position (further if that pose collides), resets
the policy, and counts it. "Lane centre" is everywhere the middle between the painted yellow and white
lines (Track.lane_pose), never the simulator's lane curve; |dist| is the distance from it.
--baseline privileged (nav/privileged.py) knows its true pose and follows that centre (--offset M: M m to
the right, + towards the white line): a calibrated harness charges it nothing, and charges it offset.

Latency: each command is held for k = max(1, round(t * frame_rate)) simulator frames, t = the median of the
policy's last 20 measured call times (the first call, with compilation, is a warm-up and not counted), so
a slow model steers less often, as on the robot; --latency-frames N fixes k. --delay also applies each
command only after the compute time (the previous command keeps running meanwhile).
Python: result = evaluate(policy, scene="lane", outer=2, inner=3) with any policy (nav/policy.py).
--json starts with the run record (command, commit, machine, date: vitjax/run_record.py); the README's Tables
II and III are rendered from such files in results/closed_loop/ (python -m results.render).
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np

from nav import infractions as inf
from sim.client import MAPS_DIR, SimClient, SimError
from vitjax.cli_exit import EXIT_REFUSED
from vitjax.execution import DRIVING_DTYPES, driving_dtype
from vitjax.output_path import check_writable
from vitjax.resolution import resolution_error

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


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's default prints the usage too)
        print(f"evaluate: error: {message}", file=sys.stderr)
        sys.exit(EXIT_REFUSED)


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad size {text!r}: need WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= w <= 2048 and 16 <= h <= 2048):
        raise argparse.ArgumentTypeError(f"bad size {text!r}: each side must be 16..2048")
    return w, h


def main(argv=None) -> int:
    p = _Parser(prog="python -m nav.evaluate", description=__doc__.split("\n")[0])
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", help="train.run directory with the model to drive (vitjax.load)")
    who.add_argument("--baseline", choices=["hsv", "dt-core", "dt-core-agent", "privileged"],
                     help="hsv: HSV lines + our controller; dt-core: Duckietown's lane follower (nav/dtcore/), "
                          "dt-core-agent: the same with dt-core's simulator-specific agent.yaml parameters; "
                          "privileged: the true pose on the painted lane centre (nav/privileged.py), the "
                          "harness's yardstick")
    p.add_argument("--scene", choices=sorted(SCENES), default="lane")
    p.add_argument("--map", help="a map of sim/maps (default: the scene's training map; held out: "
                                 + ", ".join(f"{k} {v}" for k, v in HELD_OUT.items()) + ")")
    p.add_argument("--compute-dtype", choices=DRIVING_DTYPES, default="auto",
                   help="--run: ViT matmuls in bfloat16 (f32 accumulation) or float32; auto (default): bf16 on a "
                        "GPU/TPU or a CPU with AVX512-BF16/AMX, else float32")
    p.add_argument("--laps", type=int, default=5, help="N // 2 outer laps, the rest inner (default 5)")
    p.add_argument("--outer", type=int, help="outer laps (overrides --laps)")
    p.add_argument("--inner", type=int, help="inner laps (overrides --laps)")
    p.add_argument("--resolution", type=int,
                   help="network / HSV input R (default: model's; hsv 480); dt-core: line detector image height "
                        "(default 120, dt-core's 160x120)")
    p.add_argument("--sim-resolution", type=_size, default=(640, 480), help="camera WxH (default 640x480)")
    p.add_argument("--latency-frames", type=int, help="hold each command N frames (default: measured)")
    p.add_argument("--delay", action="store_true", help="apply each command after its compute time")
    p.add_argument("--max-seconds", type=float, default=150.0, help="simulated seconds allowed per lap")
    p.add_argument("--ranges", default="dt-core", choices=["dt-core", "sim"], help="hsv colour ranges")
    p.add_argument("--offset", type=float, default=0.0,
                   help="privileged: drive M m right (+, towards the white line) or left (-) of the lane "
                        "centre")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--plot", help="write the top-down trajectory PNG here")
    a = p.parse_args(argv)
    outer = a.outer if a.outer is not None else (a.laps // 2 if a.inner is None else 0)
    inner = a.inner if a.inner is not None else (a.laps - a.laps // 2 if a.outer is None else 0)
    if a.laps < 1 or outer < 0 or inner < 0 or outer + inner < 1:
        p.error("need at least one lap (--laps >= 1, --outer/--inner >= 0)")
    if a.resolution is not None and (bad := resolution_error(a.resolution, "--resolution")):
        p.error(bad)
    if a.latency_frames is not None and not 1 <= a.latency_frames <= 300:
        p.error(f"--latency-frames must be 1..300, got {a.latency_frames}")
    if not a.max_seconds > 0:
        p.error(f"--max-seconds must be > 0, got {a.max_seconds}")
    map_name = a.map or SCENES[a.scene]
    try:
        map_file = map_path(map_name)
    except ValueError as e:
        p.error(str(e))
    if a.offset and a.baseline != "privileged":
        p.error("--offset is for --baseline privileged")
    if not (math.isfinite(a.offset) and abs(a.offset) <= 0.2):
        p.error(f"--offset must be within +-0.2 m, got {a.offset}")
    for flag, path in (("--json", a.json), ("--plot", a.plot)):
        if path:
            try:
                check_writable(path, flag)  # before the laps are driven
            except ValueError as e:
                p.error(str(e))
    sim = observe = None  # set by a driver that needs the simulator before the laps (privileged)
    if a.run:
        import vitjax
        from nav.policy import vit_policy
        from vitjax import backbones
        from vitjax.store import CheckpointFormatError

        try:
            model = vitjax.load(a.run)
        except (CheckpointFormatError, OSError) as e:
            p.error(str(e))
        dtype = driving_dtype(a.compute_dtype)
        policy = vit_policy(model, task=a.scene, resolution=a.resolution, compute_dtype=dtype)
        name, res = backbones.name(model.config.backbone), a.resolution or model.resolution
    elif a.baseline == "privileged":  # it needs the obstacles' collision boxes: the simulator first
        from nav.privileged import PrivilegedPolicy, observe

        try:
            sim = SimClient(map_name, width=a.sim_resolution[0], height=a.sim_resolution[1])
        except SimError as e:
            print(f"evaluate: error: {e}", file=sys.stderr)
            return 1
        track = inf.Track.from_map(map_file)
        policy = PrivilegedPolicy(track, offset=a.offset, obstacles=sim.objects())
        name, res = "privileged" + (f" {a.offset:+.2f} m" if a.offset else ""), None
    elif a.baseline in ("dt-core", "dt-core-agent"):
        from nav.dtcore import DtCorePolicy

        res = a.resolution or 120
        policy = DtCorePolicy(img_height=res, params="agent" if a.baseline == "dt-core-agent" else "default")
        name = a.baseline
    else:
        from nav.hsv_baseline import HsvPolicy

        res = a.resolution or 480
        policy, name = HsvPolicy(task=a.scene, resolution=res, ranges=a.ranges), f"hsv ({a.ranges})"
    try:
        result = evaluate(policy, a.scene, outer, inner, sim_size=a.sim_resolution,
                          latency_frames=a.latency_frames, delay=a.delay, max_seconds=a.max_seconds,
                          top_down=bool(a.plot), sim=sim, observe=observe, map_name=map_name)
    except SimError as e:
        print(f"evaluate: error: {e}", file=sys.stderr)
        return 1
    finally:
        if sim is not None:  # the privileged driver's (evaluate closes its own)
            sim.close()
    print(table(result, name, res))
    image = result.pop("top_down")
    result.update(model=name, resolution=res, sim_resolution=list(a.sim_resolution), source=a.run or a.baseline,
                  max_seconds=a.max_seconds, latency_frames=a.latency_frames, delay=a.delay)
    if a.run:
        result["compute_dtype"] = dtype or "float32"
    if a.baseline == "privileged":
        result["offset_m"] = a.offset
    if a.plot:
        from nav import trajectory_plot

        trajectory_plot.save(a.plot, trajectory_plot.draw(image, result["grid"], result["tile_size"],
                                                          result["runs"]))
        print(f"wrote {a.plot}")
    if a.json:
        from vitjax import run_record

        run_record.write(a.json, result, "nav.evaluate", argv, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
