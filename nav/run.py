"""Drive with a trained model: the robot loop over a simulator, a Duckiebot, video, camera or folder of frames.

    python -m nav.run --run runs/cpu --source sim:vitjax_loop --task lane --resolution 240 --frames 300 --record runs/drive.mp4
    python -m nav.run --run runs/cpu --source drive.mp4 --task obstacles --commands runs/commands.jsonl
    python -m nav.run --run runs/cpu --source 0 --task lane           # camera index 0
    python -m nav.run --run runs/sim --source sim:vitjax_obstacles --task obstacles --form ground --frames 600
    python -m nav.run --run runs/cpu --source duckiebot:vitbot --host vitbot.local --resolution 240   # a robot
    python -m nav.run --run runs/cpu --source duckiebot:vitbot --calibration kinematics/vitbot.yaml
    python -m nav.run --run runs/sim_240.onnx --runtime openvino --source sim:vitjax_loop --task lane --frames 300

--runtime jax (default) runs the model directory's one compiled function per frame (vitjax.nav.step);
onnxruntime, openvino and openvino-f32 run an ONNX file written by `python -m convert.flax_to_onnx` inside the
same per-frame pipeline (nav/robot/onnx_policy.py: the same resize, normalisation and controller).

With the simulator the commands drive the simulated Duckiebot; with `duckiebot:NAME` the robot's camera is the
source and its wheels take the commands through dt-core's kinematics (nav/robot/duckiebot.py, nav/robot/kinematics.py;
`--commands` also logs them); otherwise they are written as JSON lines (`--commands`, default stdout).
Fail-safes (no frame within a period, a bad frame, a model error, a dropped robot connection) send (0, 0) and
say why; Ctrl-C or SIGTERM sends (0, 0) last. A robot unreachable for --reconnect-timeout s ends the run with
exit code 1 and one line saying so.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from nav.robot import duckiebot_flags  # light: the link (and the SDK) load only when a robot is the source
from nav.robot.onnx_policy import RUNTIMES
from vitjax.controller import FORMS
from vitjax.ground_control import GroundParams
from cli.one_line_parser import OneLineParser
from cli import execution_flags


def _video_only(path) -> str | None:
    """An existing --record is replaced only when it is a video (MP4/MOV, AVI or Matroska), never another file."""
    with open(path, "rb") as f:
        head = f.read(12)
    video = head[4:8] == b"ftyp" or (head[:4] == b"RIFF" and head[8:12] == b"AVI ") or head[:4] == b"\x1aE\xdf\xa3"
    return None if video else "is not a video file"


def _log_only(path) -> str | None:
    """An existing --commands is replaced only when it is a command log (JSON lines of t, v, omega) or empty."""
    with open(path, "rb") as f:
        first = f.readline(4096)
    try:
        ok = not first or set(json.loads(first)) == {"t", "v", "omega"}
    except (ValueError, TypeError):
        ok = False
    return None if ok else "is not a command log written by python -m nav.run"


def _onnx_pilot(args, ground):
    """--runtime onnxruntime | openvino[-f32]: the ONNX file's policy; ValueError (one line) when it cannot drive."""
    from nav.robot.onnx_policy import missing_package, onnx_policy

    if args.compute_dtype != "auto":
        raise ValueError(f"--compute-dtype applies to --runtime jax; {args.runtime} picks its own precision "
                         "(openvino-f32 forces float32)")
    if args.attention != "auto":
        raise ValueError(f"--attention applies to --runtime jax; {args.runtime} runs its own attention")
    if missing := missing_package(args.runtime):
        raise ValueError(f"--runtime {args.runtime} needs {missing}: pip install -e '.[bench]'")
    if args.run.is_dir():
        raise ValueError(f"--runtime {args.runtime} runs an .onnx file, and {args.run} is a directory (export it: "
                         f"python -m convert.flax_to_onnx --run {args.run} --out MODEL.onnx)")
    return onnx_policy(args.run, args.runtime, task=args.task, resolution=args.resolution, form=args.form,
                       ground=ground)


def main(argv=None) -> int:
    parser = OneLineParser("nav.run", prog="python -m nav.run", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, type=Path,
                        help="training run directory (or its model/); with an ONNX --runtime, the .onnx file")
    parser.add_argument("--runtime", choices=("jax",) + RUNTIMES, default="jax",
                        help="what runs the network: jax (default), or an ONNX runtime for a convert.flax_to_onnx file")
    parser.add_argument("--source", required=True,
                        help="sim[:MAP], duckiebot:NAME, a video file, a camera index, or a folder")
    parser.add_argument("--task", choices=("lane", "obstacles"), default="lane")
    parser.add_argument("--resolution", type=int, default=None, help="network input R (default: training R)")
    parser.add_argument("--form", choices=FORMS, default="proportional",
                        help="controller: the authors' proportional (default) or integrating form, or ground "
                             "(vitjax/ground_control.py: lane model, speed law, passing)")
    execution_flags.add_arguments(parser)
    parser.add_argument("--rate", type=float, default=15.0, help="loop rate in Hz")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many driven frames")
    parser.add_argument("--record", type=Path, default=None, help="overlay video (.mp4) to write")
    parser.add_argument("--commands", type=Path, default=None, help="JSON-lines command log (no simulator)")
    duckiebot_flags.add_arguments(parser)
    args = parser.parse_args(argv)

    import vitjax  # imported after parsing, so that --help and usage errors stay quick
    from nav.robot import frame_sources
    from nav.robot import overlay
    from nav.robot import policy
    from nav.robot import loop as robot_loop
    from sim.client import SimError
    from cli.exit_codes import EXIT_REFUSED
    from cli.output_path import check_writable
    from vitjax.atomic_dir import check_output

    log = lambda msg: print(f"nav.run: {msg}", file=sys.stderr, flush=True)
    try:
        for flag in ("--rate", "--reconnect-timeout", "--command-timeout"):  # inf and nan too, before the model
            value = getattr(args, flag[2:].replace("-", "_"))
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{flag} must be a finite number > 0, got {value}")
        if args.frames is not None and args.frames < 1:
            raise ValueError(f"--frames must be at least 1, got {args.frames}")
        inputs = [("--run", args.run)] + ([("--source", args.source)] if Path(args.source).exists() else [])
        for flag, path, owner in (("--record", args.record, _video_only), ("--commands", args.commands, _log_only)):
            if path is not None:  # before the model loads and the camera opens; never an input, never foreign
                check_output(check_writable(path, flag), overwrite=True, owner=owner, inputs=inputs, flag=flag)
        ground = GroundParams(period=1.0 / args.rate)  # its state moves at the loop rate
        if args.runtime == "jax":
            from vitjax import fastest

            model = vitjax.load(args.run)
        else:
            pilot = _onnx_pilot(args, ground)
        if args.source.startswith("duckiebot:"):
            from nav.robot import duckiebot  # OpenCV; the SDK loads when it connects

            source = duckiebot.open_link(args.source, args, log)
        else:
            source = frame_sources.open_source(args.source)
    except (ValueError, SimError) as e:  # SourceError, CheckpointFormatError, bad config or output path
        print(f"nav.run: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    if args.runtime == "jax":  # timed (or read from the cache) once the source is known to open
        try:
            choice = fastest.resolve(model, args.resolution, args.compute_dtype, args.attention)
            pilot = policy.vit_policy(model, task=args.task, resolution=args.resolution, form=args.form,
                                      compute_dtype=choice["compute_dtype"], attention=choice["attention"],
                                      ground=ground)
        except ValueError as e:  # a resolution the model cannot take
            source.close()
            print(f"nav.run: error: {e}", file=sys.stderr)
            return EXIT_REFUSED
        log(fastest.summary(choice))
    if isinstance(source, frame_sources.SimDrive):
        wheels = source
    elif args.source.startswith("duckiebot:"):  # the robot's wheels; --commands also logs what they were sent
        logged = args.commands is not None
        wheels = frame_sources.AlsoLogged(source, frame_sources.CommandLog(args.commands)) if logged else source
    else:
        wheels = frame_sources.CommandLog(args.commands)
    recorder = overlay.OverlayRecorder(args.record, args.rate) if args.record else None
    r = pilot.pilot.config.resolution if args.runtime == "jax" else pilot.resolution
    log(f"driving {args.task} at {r}x{r} from {args.source} ({args.runtime})")
    try:
        stats = robot_loop.run_loop(source, wheels, pilot, rate_hz=args.rate, max_frames=args.frames,
                                    on_frame=recorder, log=log)
    finally:
        source.close()
        if recorder:
            recorder.close()
        if wheels is not source:
            wheels.close()
    log(f"ended: {stats['reason']}; {robot_loop.latency_summary(stats['latencies_s'][1:])} (first frame compiles)")
    if stats["stops"]:
        log(f"fail-safe stops: {stats['stops']}")
    if recorder:
        log(f"wrote {args.record}")
    if stats.get("lost"):
        print(f"nav.run: error: {stats['lost']}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
