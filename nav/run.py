"""Drive with a trained model: the robot loop over a simulator, video, camera or folder of frames.

    python -m nav.run --run runs/cpu --source sim:vitjax_loop --task lane --resolution 240 --frames 300 --record runs/drive.mp4
    python -m nav.run --run runs/cpu --source drive.mp4 --task obstacles --commands runs/commands.jsonl
    python -m nav.run --run runs/cpu --source 0 --task lane           # camera index 0

With the simulator the commands drive the simulated Duckiebot; otherwise they are written as JSON lines
(`--commands`, default stdout), the hand-off point to a robot's wheel driver. Fail-safes (no frame within a
period, a bad frame, a model error) send (0, 0) and say why; Ctrl-C sends (0, 0) last.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nav.run", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, type=Path, help="training run directory (or its model/)")
    parser.add_argument("--source", required=True, help="sim[:MAP], a video file, a camera index, or a folder")
    parser.add_argument("--task", choices=("lane", "obstacles"), default="lane")
    parser.add_argument("--resolution", type=int, default=None, help="network input R (default: training R)")
    parser.add_argument("--form", choices=("proportional", "integrating"), default="proportional")
    parser.add_argument("--compute-dtype", choices=("bfloat16",), default=None,
                        help="ViT matmuls in bf16 with f32 accumulation (faster on CPUs with AVX512-BF16/AMX)")
    parser.add_argument("--rate", type=float, default=15.0, help="loop rate in Hz")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many driven frames")
    parser.add_argument("--record", type=Path, default=None, help="overlay video (.mp4) to write")
    parser.add_argument("--commands", type=Path, default=None, help="JSON-lines command log (no simulator)")
    args = parser.parse_args(argv)

    import vitjax  # imported after parsing, so that --help and usage errors stay quick
    from nav import frame_sources, overlay, policy, robot_loop
    from sim.client import SimError
    from vitjax.cli_exit import EXIT_REFUSED
    from vitjax.output_path import check_writable

    try:
        if args.rate <= 0:
            raise ValueError(f"--rate must be positive, got {args.rate}")
        if args.frames is not None and args.frames < 1:
            raise ValueError(f"--frames must be at least 1, got {args.frames}")
        for flag, path in (("--record", args.record), ("--commands", args.commands)):
            if path is not None:
                check_writable(path, flag)  # before the model loads and the camera opens
        model = vitjax.load(args.run)
        pilot = policy.vit_policy(model, task=args.task, resolution=args.resolution, form=args.form,
                                  compute_dtype=args.compute_dtype)
        source = frame_sources.open_source(args.source)
    except (ValueError, SimError) as e:  # SourceError, CheckpointFormatError, bad config or output path
        print(f"nav.run: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    wheels = source if isinstance(source, frame_sources.SimDrive) else frame_sources.CommandLog(args.commands)
    recorder = overlay.OverlayRecorder(args.record, args.rate) if args.record else None
    log = lambda msg: print(f"nav.run: {msg}", file=sys.stderr, flush=True)
    log(f"driving {args.task} at {pilot.pilot.config.resolution}x{pilot.pilot.config.resolution} from {args.source}")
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
