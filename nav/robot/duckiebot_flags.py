"""nav.run's flags for `--source duckiebot:NAME`, and opening the robot link from them.

    python -m nav.run --run runs/cpu --source duckiebot:vitbot --host vitbot.local --calibration vitbot.yaml

Kept apart from nav/robot/duckiebot.py so that `nav.run --help` and usage errors stay quick: this module imports only
the kinematics; the SDK, OpenCV and JAX load when a robot is actually opened.
"""

from __future__ import annotations

from nav.robot.kinematics import FIELDS, Kinematics

DEFAULT_PORT = 11911  # the robot's DTPS switchboard (duckietown-sdk's DEFAULT_ROBOT_SWITCHBOARD_PORT)


def add_arguments(parser) -> None:
    g = parser.add_argument_group("Duckiebot (--source duckiebot:NAME)")
    g.add_argument("--host", default=None, help="the robot's address (default NAME.local, as the SDK)")
    g.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"its DTPS port (default {DEFAULT_PORT})")
    g.add_argument("--calibration", default=None, help="dt-core kinematics calibration (kinematics/NAME.yaml)")
    for name in FIELDS:
        g.add_argument(f"--{name.replace('_', '-')}", dest=name, type=float, default=None,
                       help=f"kinematics {name} (default {getattr(Kinematics, name)}, or the calibration's)")
    g.add_argument("--reconnect-timeout", type=float, default=10.0,
                   help="give up (exit 1) after this many seconds without the robot (default 10)")
    g.add_argument("--command-timeout", type=float, default=1.0,
                   help="the link stops the wheels when the loop sends nothing this long (default 1)")


def open_link(spec: str, args, log):
    """The DuckiebotLink for `--source duckiebot:NAME` and nav.run's flags; SourceError (one line) if it fails."""
    from nav.robot.duckiebot import DuckiebotLink
    from nav.robot.frame_sources import SourceError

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
