"""nav.run's flags for `--source duckiebot:NAME` (nav/robot/duckiebot.py's open_link opens the robot from them).

    python -m nav.run --run runs/cpu --source duckiebot:vitbot --host vitbot.local --calibration vitbot.yaml

Kept apart from nav/robot/duckiebot.py so that `nav.run --help` and usage errors stay quick: this module imports only
the kinematics; the link (OpenCV, and the SDK when it connects) loads when a robot is actually opened. The link's
default port lives here and nav/robot/duckiebot.py imports it, never the other way round.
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
