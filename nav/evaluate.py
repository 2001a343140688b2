"""Closed-loop evaluation in the simulator: laps, minor and major infractions (the paper's Tables II and III).

    python -m nav.evaluate --run runs/sim --scene lane --laps 5 --resolution 240 --json eval.json --plot eval.png
    python -m nav.evaluate --run runs/sim --scene obstacles --map vitjax_heldout_obstacles [--compute-dtype float32]
    python -m nav.evaluate --run runs/sim --scene obstacles --incidents runs/eval/incidents   # why each infraction
    python -m nav.evaluate --baseline hsv --scene lane --laps 5 [--resolution 480] [--sim-resolution 640x480]
                           [--latency-frames N] [--delay] [--max-seconds 150] [--ranges dt-core|sim]
    python -m nav.evaluate --baseline dt-core --scene lane --laps 5 [--resolution 120]   # dt-core's lane follower
    python -m nav.evaluate --baseline dt-core-agent --scene lane --laps 5 --max-seconds 300   # its sim parameters
    python -m nav.evaluate --baseline privileged --scene lane --laps 5 [--offset 0.07]   # the yardstick
    python -m nav.evaluate --run runs/sim --scene obstacles --controller ground   # our own controller form
    python -m nav.evaluate --baseline labels --scene obstacles --controller ground   # perfect perception
    python -m nav.evaluate --run runs/sim --scene obstacles --map vitjax_heldout_obstacles --layout random --seed 3
    python -m nav.evaluate --run runs/sim --scene lane --map vitjax_heldout [--distortion] [--domain-rand]

Scenes: lane -> sim/maps/vitjax_loop.yaml, obstacles -> vitjax_obstacles.yaml, the maps the training frames
come from; --map picks another (held out: vitjax_heldout, vitjax_heldout_obstacles; the scene still sets the
rules). --layout random --seed K (obstacles) moves the map's road objects to random places along either lane
(nav/closedloop/layouts.py: a pure function of map and seed, recorded in the JSON). Held-out conditions:
--distortion gives the camera the simulator's fisheye distortion (as a real Duckiebot's and AIDO's), --domain-rand
randomises lighting and textures (gym-duckietown's domain randomisation, fixed per episode). A --run model
drives with the compute dtype and attention that run fastest on this machine (--compute-dtype / --attention
auto: timed at first use, cached, recorded in the JSON). --laps N drives N // 2 outer laps then the rest inner
(5 = the paper's 2 outer + 3 inner), one episode per direction, each started on the painted lane centre of
the loop's first straight tile (moved along while an obstacle is within 0.6 m ahead); --outer/--inner set
them directly. A lap is one loop length of progress along the road axis (nav/closedloop/infractions.py: Track,
Progress).

Infractions (nav/closedloop/infractions.py): minor = a footprint corner passes the middle of the white or yellow
line, once per excursion, an excursion ending at the lap line at the latest (obstacles: yellow allowed,
light contact with an obstacle is minor); major =
off the road, collision, or stuck (no new progress for 4 s). After a major the harness puts the robot back
on the painted lane centre 0.1 m ahead of its last on-road position (further if that pose collides), resets
the policy, and counts it. "Lane centre" is everywhere the middle between the painted yellow and white
lines (Track.lane_pose), never the simulator's lane curve; |dist| is the distance from it.
--baseline privileged (nav/closedloop/privileged.py) knows its true pose and follows that centre (--offset M: M m to
the right, + towards the white line): a calibrated harness charges it nothing, and charges it offset.
--controller picks the controller form of a --run model or of --baseline labels (the simulator's own labels as
the class map, nav/closedloop/label_driver.py: the controller's ceiling, apart from perception): proportional
(the authors' deployed agent, default), integrating (the paper's equation) or ground (vitjax/ground_control.py);
the JSON records the form and every parameter. --speed V sets the commanded forward speed of any driver (our
controllers' v, dt-core's v_bar), so that two drivers can be compared at the same speed.

Latency: each command is held for k = max(1, round(t * frame_rate)) simulator frames, t = the median of the
policy's last 20 measured call times (the first call, with compilation, is a warm-up and not counted), so
a slow model steers less often, as on the robot; --latency-frames N fixes k. --delay also applies each
command only after the compute time (the previous command keeps running meanwhile).
Python: result = evaluate(policy, scene="lane", outer=2, inner=3) with any policy (nav/robot/policy.py).
--json starts with the run record (command, commit, machine, date: cli/run_record.py); the README's Tables
II and III are rendered from such files in results/closed_loop/ (python -m results.render).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile

from cli.one_line_parser import OneLineParser
from cli import execution_flags, results_json, run_record
from cli.output_path import check_writable
from nav.closedloop import harness, incidents, layouts, trajectory_plot
from nav.closedloop import infractions as inf
from sim.client import SimClient, SimError
from vitjax import controller
from vitjax.atomic_dir import atomic_directory, check_output
from vitjax.resolution import resolution_error

MODULE = "nav.evaluate"

def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad size {text!r}: need WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= w <= 2048 and 16 <= h <= 2048):
        raise argparse.ArgumentTypeError(f"bad size {text!r}: each side must be 16..2048")
    return w, h


@dataclasses.dataclass(frozen=True)
class Driver:
    """Who drives the laps: the policy, its name and input resolution (the table's and the JSON's), and what it
    brings besides: the simulator it needed before the laps (privileged: the obstacles), the harness's `observe`
    hook, and its own JSON fields."""

    policy: object
    name: str
    resolution: int | None
    sim: object = None
    observe: object = None
    extra: dict = dataclasses.field(default_factory=dict)


def main(argv=None) -> int:
    p = _parser()
    a = p.parse_args(argv)
    outer = a.outer if a.outer is not None else (a.laps // 2 if a.inner is None else 0)
    inner = a.inner if a.inner is not None else (a.laps - a.laps // 2 if a.outer is None else 0)
    map_name = _check(p, a, outer, inner)
    with tempfile.TemporaryDirectory(prefix="vitjax-layout-") as folder:
        layout = _layout(p, a, map_name)
        drive_map = str(layouts.write_map(layout, folder)) if layout else map_name
        try:
            driver = _driver(p, a, drive_map)
            result = _drive(a, driver, outer, inner, drive_map)
        except SimError as e:
            print(f"evaluate: error: {e}", file=sys.stderr)
            return 1
    print(harness.table(result, driver.name, driver.resolution))
    image = result.pop("top_down")
    result.update(map=map_name, layout=layout, distortion=a.distortion, domain_rand=a.domain_rand,
                  model=driver.name, resolution=driver.resolution, sim_resolution=list(a.sim_resolution),
                  source=a.run or a.baseline, max_seconds=a.max_seconds, latency_frames=a.latency_frames,
                  delay=a.delay, speed=a.speed, **driver.extra)
    _write(a, result, image, argv)
    return 0


def _parser() -> _Parser:
    p = OneLineParser("evaluate", prog="python -m nav.evaluate", description=__doc__.split("\n")[0])
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", help="train.run directory with the model to drive (vitjax.load)")
    who.add_argument("--baseline", choices=["hsv", "dt-core", "dt-core-agent", "privileged", "labels"],
                     help="hsv: HSV lines + our controller; dt-core: Duckietown's lane follower (nav/closedloop/dtcore/), "
                          "dt-core-agent: the same with dt-core's simulator-specific agent.yaml parameters; "
                          "privileged: the true pose on the painted lane centre (nav/closedloop/privileged.py), the "
                          "harness's yardstick; labels: the simulator's labels as the class map, driving --controller")
    p.add_argument("--speed", type=float,
                   help="commanded forward speed v (DuckietownEnv / dt-core units, m/s): our controllers' v "
                        "(default 0.22), dt-core's v_bar (default 0.19, agent.yaml 0.1), the privileged driver's")
    p.add_argument("--controller", choices=controller.FORMS, default="proportional",
                   help="--run / --baseline labels: the controller form (default proportional, the authors' agent)")
    p.add_argument("--scene", choices=sorted(harness.SCENES), default="lane")
    p.add_argument("--map", help="a map of sim/maps (default: the scene's training map; held out: "
                                 + ", ".join(f"{k} {v}" for k, v in harness.HELD_OUT.items()) + ")")
    execution_flags.add_arguments(p, "--run: ")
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
    p.add_argument("--layout", choices=["map", "random"], default="map",
                   help="obstacles: the map's own object places (default), or random ones (--seed)")
    p.add_argument("--seed", type=int, default=0, help="--layout random: which layout (default 0)")
    p.add_argument("--distortion", action="store_true", help="the fisheye camera distortion of a real Duckiebot")
    p.add_argument("--domain-rand", action="store_true", help="randomised lighting and textures")
    p.add_argument("--incidents", help="write one PNG strip per infraction and incidents.json (with causes) into "
                                       "this directory (nav/closedloop/incidents.py)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--plot", help="write the top-down trajectory PNG here")
    return p


def _inputs(a) -> list[tuple[str, str]]:
    """What the outputs must never replace: the model directory."""
    return [("--run", a.run)] if a.run else []


def _check(p, a, outer: int, inner: int) -> str:
    """Refuse (p.error: one line, exit 2) the first bad flag, before anything loads or drives -> the map's name."""
    if a.laps < 1 or outer < 0 or inner < 0 or outer + inner < 1:
        p.error("need at least one lap (--laps >= 1, --outer/--inner >= 0)")
    if a.resolution is not None and (bad := resolution_error(a.resolution, "--resolution")):
        p.error(bad)
    if a.latency_frames is not None and not 1 <= a.latency_frames <= 300:
        p.error(f"--latency-frames must be 1..300, got {a.latency_frames}")
    if not (math.isfinite(a.max_seconds) and a.max_seconds > 0):
        p.error(f"--max-seconds must be a finite number > 0, got {a.max_seconds}")
    map_name = a.map or harness.SCENES[a.scene]
    try:
        harness.map_path(map_name)
    except ValueError as e:
        p.error(str(e))
    if a.layout == "random" and a.scene != "obstacles":
        p.error("--layout random moves the road objects: it needs --scene obstacles")
    if a.seed != 0 and a.layout != "random":
        p.error("--seed picks a random layout: it needs --layout random")
    if not 0 <= a.seed < 2**32:
        p.error(f"--seed must be 0..{2**32 - 1}, got {a.seed}")
    if a.speed is not None and not (math.isfinite(a.speed) and 0 < a.speed <= 1):
        p.error(f"--speed must be within (0, 1] m/s, got {a.speed}")
    if a.controller != "proportional" and not (a.run or a.baseline == "labels"):
        p.error("--controller is for --run and --baseline labels")
    if a.offset and a.baseline != "privileged":
        p.error("--offset is for --baseline privileged")
    if not (math.isfinite(a.offset) and abs(a.offset) <= 0.2):
        p.error(f"--offset must be within +-0.2 m, got {a.offset}")
    try:  # before the laps are driven; an existing output is replaced only when it is ours (cli/results_json.py)
        if a.json:
            results_json.check_json(a.json, MODULE, _inputs(a))
        if a.plot:
            check_output(check_writable(a.plot, "--plot"), overwrite=True, owner=trajectory_plot.png_only,
                         inputs=_inputs(a), flag="--plot")
        if a.incidents:
            check_output(a.incidents, overwrite=True, owner=incidents.owner, inputs=_inputs(a), flag="--incidents")
    except ValueError as e:
        p.error(str(e))
    return map_name


def _layout(p, a, map_name: str) -> dict | None:
    """--layout random: the layout of (map, --seed) (nav/closedloop/layouts.py); p.error if the map's road
    objects cannot be placed."""
    if a.layout != "random":
        return None
    try:
        return layouts.random_layout(map_name, a.seed)
    except layouts.LayoutError as e:
        p.error(str(e))


def _driver(p, a, map_name: str) -> Driver:
    if a.run:
        return _model_driver(p, a)
    if a.baseline == "privileged":
        return _privileged_driver(a, map_name)
    if a.baseline == "labels":
        return _label_driver(a, map_name)
    if a.baseline in ("dt-core", "dt-core-agent"):
        from nav.closedloop.dtcore import DtCorePolicy

        from nav.closedloop.dtcore.policy import PARAMS

        res = a.resolution or 120
        params = "agent" if a.baseline == "dt-core-agent" else "default"
        lane = PARAMS[params][1] if a.speed is None else dataclasses.replace(PARAMS[params][1], v_bar=a.speed)
        return Driver(DtCorePolicy(img_height=res, params=params, controller=lane), a.baseline, res,
                      extra={"v_bar": lane.v_bar})
    from nav.closedloop.hsv_baseline import HsvPolicy

    res = a.resolution or 480
    policy = HsvPolicy(task=a.scene, resolution=res, ranges=a.ranges, **_speed(a))
    return Driver(policy, f"hsv ({a.ranges})", res)


def _speed(a) -> dict:
    """--speed as our controllers' ControllerConfig argument (none: its default v)."""
    return {} if a.speed is None else {"v": a.speed}


def _model_driver(p, a) -> Driver:
    """--run: the trained model through the robot's policy (nav/robot/policy.py); a bad directory is p.error."""
    import vitjax
    from nav.robot.policy import vit_policy
    from vitjax import backbones
    from vitjax.store import CheckpointFormatError

    try:
        model = vitjax.load(a.run)
    except (CheckpointFormatError, OSError) as e:
        p.error(str(e))
    from vitjax import fastest

    try:
        choice = fastest.resolve(model, a.resolution, a.compute_dtype, a.attention)
    except ValueError as e:
        p.error(str(e))
    print(f"nav.evaluate: {fastest.summary(choice)}", file=sys.stderr, flush=True)
    policy = vit_policy(model, task=a.scene, resolution=a.resolution, compute_dtype=choice["compute_dtype"],
                        attention=choice["attention"], form=a.controller, **_speed(a))
    return Driver(policy, backbones.name(model.config.backbone), a.resolution or model.resolution,
                  extra={"compute_dtype": choice["compute_dtype"] or "float32", "attention": choice["attention"],
                         "execution_choice": {k: choice[k] for k in ("winner", "chosen_by", "ms")},
                         "controller": dataclasses.asdict(policy.pilot.config.controller)})


def _label_driver(a, map_name: str) -> Driver:
    """Perfect perception: the labels of the simulator the harness drives (opened here; SimError if it cannot)."""
    from nav.closedloop.label_driver import LabelPolicy

    sim = SimClient(map_name, width=a.sim_resolution[0], height=a.sim_resolution[1], domain_rand=a.domain_rand,
                    distortion=a.distortion)
    res = a.resolution or 240
    config = controller.ControllerConfig(task=a.scene, form=a.controller, **_speed(a))
    return Driver(LabelPolicy(sim, config, res), f"labels ({a.controller})", res, sim=sim,
                  extra={"controller": dataclasses.asdict(config)})


def _privileged_driver(a, map_name: str) -> Driver:
    """The yardstick needs the obstacles' collision boxes: it opens the simulator first (SimError if it cannot)."""
    from nav.closedloop.privileged import PrivilegedPolicy, observe

    sim = SimClient(map_name, width=a.sim_resolution[0], height=a.sim_resolution[1], domain_rand=a.domain_rand,
                    distortion=a.distortion)
    track = inf.Track.from_map(harness.map_path(map_name))
    policy = PrivilegedPolicy(track, offset=a.offset, obstacles=sim.objects(), **_speed(a))
    name = "privileged" + (f" {a.offset:+.2f} m" if a.offset else "")
    return Driver(policy, name, None, sim=sim, observe=observe, extra={"offset_m": a.offset})


def _drive(a, driver: Driver, outer: int, inner: int, map_name: str) -> dict:
    """harness.evaluate under the flags; closes the simulator the driver opened (evaluate closes its own)."""
    try:
        return harness.evaluate(driver.policy, a.scene, outer, inner, sim_size=a.sim_resolution,
                                latency_frames=a.latency_frames, delay=a.delay, max_seconds=a.max_seconds,
                                top_down=bool(a.plot or a.incidents), sim=driver.sim, observe=driver.observe,
                                map_name=map_name, domain_rand=a.domain_rand, distortion=a.distortion,
                                incidents=bool(a.incidents))
    finally:
        if driver.sim is not None:
            driver.sim.close()


def _write(a, result: dict, image, argv) -> None:
    """--incidents (the strips and incidents.json), --plot (the top-down trajectories) and --json (the run record
    and the result, with the incidents' cause counts)."""
    found = [i for r in result["runs"] for i in r.pop("incidents", [])]
    if a.incidents:
        track = inf.Track.from_map(harness.map_path(result["map"]))  # a layout moves objects, not the road
        with atomic_directory(a.incidents, overwrite=True, owner=incidents.owner, inputs=_inputs(a),
                              flag="--incidents") as folder:
            incidents.write(folder, found, image, result["grid"], result["tile_size"], track,
                            run_record.record(MODULE, argv))
        result["incident_causes"] = incidents.cause_counts(found)
        print(f"wrote {a.incidents}: {len(found)} incidents {result['incident_causes']}")
    if a.plot:
        trajectory_plot.save(a.plot, trajectory_plot.draw(image, result["grid"], result["tile_size"],
                                                          result["runs"]), inputs=_inputs(a))
        print(f"wrote {a.plot}")
    if a.json:
        results_json.write_json(a.json, result, MODULE, argv, _inputs(a), indent=1)
        print(f"wrote {a.json}")


if __name__ == "__main__":
    sys.exit(main())
