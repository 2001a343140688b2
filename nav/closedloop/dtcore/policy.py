"""dt-core's lane-following pipeline as a driver of the closed-loop harness (the interface of nav/robot/policy.py).

    from nav.closedloop.dtcore.policy import DtCorePolicy
    policy = DtCorePolicy()                       # dt-core's defaults; img_height=480 runs the detector at 640x480
    policy = DtCorePolicy(params="agent")         # dt-core's simulator-specific parameter files (agent.yaml)
    v, omega, out = policy(frame)                 # (H, W, 3) uint8 RGB at any camera size
    out["d"], out["phi"], out["in_lane"], out["belief"], out["segments"]
    policy.reset()                                # new episode: filter back to its prior, integrals to 0

    python -m nav.evaluate --baseline dt-core --scene lane --laps 5 [--resolution 120]

Per frame, as the ROS nodes of dt-core's lane_following pass their messages: line_detector (segments in
normalised image coordinates) -> ground_projection (end points on the ground, with the homography of the
camera this frame came from: nav/closedloop/dtcore/ground_projection.py) -> lane_filter (predict with the previous
command over one control period, then update with the segments) -> lane_controller (PI on the estimate; dt
is None on the first frame after a reset, as the node's first pose has no predecessor) -> (v, omega).

Time: dt-core uses the wall clock between messages; here one call is one control period, `period` seconds
of simulated time (default 1/30 s, the harness's frame period). The harness holds each command for
round(compute time x 30) frames; this pipeline takes a few ms per frame, so that is one frame (the JSON's
hold_frames says so), and the period matches. The simulator is driven with dt-core's own (v, omega): its
DuckietownEnv turns them into wheel duty cycles with the same kinematics as dt-core's kinematics node
(radius 0.0318, k 27, gain 1, trim 0).
"""
from __future__ import annotations

import numpy as np

from nav.closedloop.dtcore import lane_controller, line_detector
from nav.closedloop.dtcore.ground_projection import GroundProjector
from nav.closedloop.dtcore.lane_controller import ControllerConfig, LaneController
from nav.closedloop.dtcore.lane_filter import FilterConfig, LaneFilter
from nav.closedloop.dtcore.line_detector import COLOR_ID, DetectorConfig, LineDetector

# dt-core's parameter files: "default" (what its lane_following demo loads) or "agent" (its simulator-specific
# files: line_detector_node/agent.yaml and lane_controller_node/agent.yaml; the other nodes have only default).
PARAMS = {"default": (line_detector.COLORS, ControllerConfig()),
          "agent": (line_detector.AGENT_COLORS, lane_controller.AGENT)}


class DtCorePolicy:
    """line detector -> ground projection -> histogram lane filter -> PI lane controller."""

    name = "dt-core"

    def __init__(self, img_height: int = 120, params: str = "default", camera: dict | None = None,
                 period: float = 1.0 / 30.0, detector: DetectorConfig | None = None,
                 lane_filter: FilterConfig | None = None, controller: ControllerConfig | None = None,
                 colors: dict | None = None):
        if params not in PARAMS:
            raise ValueError(f"params must be one of {sorted(PARAMS)}, got {params!r}")
        if isinstance(img_height, bool) or not isinstance(img_height, (int, np.integer)) or img_height < 24:
            raise ValueError(f"img_height must be an int >= 24, got {img_height!r}")
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period!r}")
        self.params = params
        self.detector = LineDetector(detector or DetectorConfig(img_height=int(img_height)),
                                     PARAMS[params][0] if colors is None else colors)
        self.filter = LaneFilter(lane_filter)
        self.controller = LaneController(controller or PARAMS[params][1])
        self.camera, self.period = camera, float(period)
        self._projectors: dict[tuple[int, int], GroundProjector] = {}
        self.reset()

    def reset(self) -> None:
        self.filter.initialize()
        self.controller.reset()
        self.last_command = None  # (v, omega) sent last; the lane filter's car_cmd

    def projector(self, width: int, height: int) -> GroundProjector:
        """The ground projection for this camera size (built once per size)."""
        key = (int(width), int(height))
        if key not in self._projectors:
            self._projectors[key] = GroundProjector(*key, camera=self.camera)
        return self._projectors[key]

    def segments(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frame -> ground segments: (N, 2, 2) end points (x forward, y left, m), (N,) colour ids."""
        found = self.detector.detect(frame)
        gp = self.projector(frame.shape[1], frame.shape[0])
        points, colors = [], []
        for name, det in found.items():
            if len(det.lines):
                points.append(gp.normalized_to_ground(det.lines.reshape(-1, 2)).reshape(-1, 2, 2))
                colors.append(np.full(len(det.lines), COLOR_ID[name]))
        if not points:
            return np.zeros((0, 2, 2)), np.zeros(0, int)
        return np.concatenate(points), np.concatenate(colors)

    def __call__(self, frame: np.ndarray):
        points, colors = self.segments(frame)
        first = self.last_command is None
        if not first:
            self.filter.predict(self.period, *self.last_command)
        self.filter.update(points, colors)
        d, phi = self.filter.estimate()
        moving = not first and self.last_command != (0.0, 0.0)
        v, omega = self.controller.step(d, phi, None if first else self.period, wheels_moving=moving)
        v, omega = float(v), float(omega)
        self.last_command = (v, omega)
        out = {"v": v, "omega": omega, "d": float(d), "phi": float(phi), "in_lane": self.filter.in_lane(),
               "belief": self.filter.belief.copy(), "segments": points, "colors": colors,
               "votes": int(self.filter.prepare(points, colors).sum())}
        return v, omega, out
