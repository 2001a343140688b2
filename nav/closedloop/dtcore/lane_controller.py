"""dt-core's lane controller: a PI controller on the lane pose (d, phi) -> (v, omega).

    from nav.closedloop.dtcore.lane_controller import LaneController
    pid = LaneController()                                  # lane_controller_node/default.yaml
    v, omega = pid.step(d, phi, dt, wheels_moving=True)     # dt None on the first step (nothing to integrate)
    pid.reset()

Facts from github.com/duckietown/dt-core (branch daffy), packages/lane_control:
- config/lane_controller_node/default.yaml: v_bar 0.19, k_d -6.0, k_theta -5, k_Id -0.3, k_Iphi 0.0,
  theta_thres_min -0.5, theta_thres_max 0.75, d_thres 0.2615, d_offset 0.0, omega_ff 0, integral_bounds
  d +-0.3, phi +-1.2, d_resolution 0.011, phi_resolution 0.051 (stop_line_slowdown is unused without stop
  lines).
- config/lane_controller_node/agent.yaml (the simulator-specific file, 2023): v_bar 0.1, k_d -10, k_theta -2.5,
  k_Id 0.0, theta_thres 0.523 (one symmetric bound, from before the min/max split), the rest as default.yaml.
- src/lane_controller_node.py (getControlAction): d_err = d - d_offset, clipped to +-d_thres; phi_err = phi,
  clipped to [theta_thres_min, theta_thres_max]; dt = time since the previous pose (None for the first);
  omega += omega_ff after the controller.
- include/lane_controller/controller.py (compute_control_action): if dt is known, d_I += d_err dt and
  phi_I += phi_err dt; each integral is clipped to its bounds, or else zeroed when |error| < its resolution;
  both are zeroed when an error's sign differs from the previous error's (np.sign: 0 counts as a sign) and
  when the last executed wheel command was (0, 0); omega = k_d d_err + k_theta phi_err + k_Id d_I +
  k_Iphi phi_I; v = v_bar.
Signs (Duckietown): d > 0 = left of the lane centre, phi > 0 = turned left, omega > 0 turns left, so the
negative gains steer back towards the centre.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """dt-core's lane_controller_node/default.yaml."""

    v_bar: float = 0.19
    k_d: float = -6.0
    k_theta: float = -5.0
    k_Id: float = -0.3
    k_Iphi: float = 0.0
    theta_thres_min: float = -0.5
    theta_thres_max: float = 0.75
    d_thres: float = 0.2615
    d_offset: float = 0.0
    omega_ff: float = 0.0
    d_integral_bounds: tuple = (-0.3, 0.3)  # (bot, top)
    phi_integral_bounds: tuple = (-1.2, 1.2)
    d_resolution: float = 0.011
    phi_resolution: float = 0.051


# lane_controller_node/agent.yaml (dt-core's simulator-specific parameters).
AGENT = ControllerConfig(v_bar=0.1, k_d=-10.0, k_theta=-2.5, k_Id=0.0, theta_thres_min=-0.523,
                         theta_thres_max=0.523)


def bound_integral(error: float, integral: float, bounds: tuple, resolution: float) -> float:
    """Anti-windup (adjust_integral): clip to bounds, else zero it when the error is below the resolution."""
    bot, top = bounds
    if integral > top:
        return top
    if integral < bot:
        return bot
    if abs(error) < resolution:
        return 0.0
    return integral


class LaneController:
    """The lane_controller node's PI law with its integral resets; state: d_I, phi_I and the last errors."""

    def __init__(self, config: ControllerConfig | None = None):
        self.config = config or ControllerConfig()
        self.reset()

    def reset(self) -> None:
        self.d_I = self.phi_I = 0.0
        self.prev_d_err = self.prev_phi_err = 0.0

    def errors(self, d: float, phi: float) -> tuple[float, float]:
        """The node's error signals: offset removed and both clipped to their thresholds."""
        c = self.config
        d_err = d - c.d_offset
        if abs(d_err) > c.d_thres:
            d_err = float(np.sign(d_err)) * c.d_thres
        return d_err, min(max(phi, c.theta_thres_min), c.theta_thres_max)

    def step(self, d: float, phi: float, dt: float | None, wheels_moving: bool = True) -> tuple[float, float]:
        """One pose estimate -> (v, omega). dt: seconds since the previous estimate (None: do not integrate);
        wheels_moving: whether the last executed wheel command was non-zero."""
        c = self.config
        d_err, phi_err = self.errors(d, phi)
        if dt is not None:
            self.d_I += d_err * dt
            self.phi_I += phi_err * dt
        self.d_I = bound_integral(d_err, self.d_I, c.d_integral_bounds, c.d_resolution)
        self.phi_I = bound_integral(phi_err, self.phi_I, c.phi_integral_bounds, c.phi_resolution)
        if np.sign(d_err) != np.sign(self.prev_d_err):
            self.d_I = 0.0
        if np.sign(phi_err) != np.sign(self.prev_phi_err):
            self.phi_I = 0.0
        if not wheels_moving:
            self.d_I = self.phi_I = 0.0
        omega = c.k_d * d_err + c.k_theta * phi_err + c.k_Id * self.d_I + c.k_Iphi * self.phi_I
        self.prev_d_err, self.prev_phi_err = d_err, phi_err
        return c.v_bar, omega + c.omega_ff

