"""The potential-field controller: patch class map -> left/right navigation masks -> (v, omega).

Sign convention (Duckietown): positive omega turns the robot LEFT. Line (or obstacle) energy on the right
half of the image is repulsive and turns the robot left, away from it; energy on the left turns it right.

Two forms share the masks:
- "proportional", the deployed agent (default): the class map is seen at a 480x480 display resolution
  (each patch counts (480 / grid)^2 display pixels); left cells weigh -0.01 and right cells +0.01 per
  display pixel and class weight; steer = sum; omega = sign(steer) * min(|steer|, 300) / 300 * omega_max.
- "integrating", the paper's equation: phi[t+1] = phi[t] - gamma * sum(P * M[t]) with P = -1 on the left
  half and +1 on the right, M the weighted mask (per patch). The paper's phi is clockwise-positive (lines
  on the right make it decrease), so omega = clip(-phi, -omega_max, omega_max).
A third form, "ground" (vitjax/ground_control.py), is this project's own: the class map projected onto the floor,
a lane model, pure pursuit, a speed law for obstacles and passing in the other lane; its phi is a state vector.
The authors' two: only rows from `roi_start` (5/8) of the image height down count (measured in display pixels, so
a patch straddling the boundary counts in part); v is fixed, and 0 when more than
`hand_stop_pixels` display pixels are `hand` (a hand in front of the camera stops the robot).

Masks per task: "lane" keeps yellow-lane on the left half and white-lane on the right half (weights 3.0 and
1.5); "obstacles" keeps white-lane 1.5, duckiebot 1.5, duck 2.0, sign 1.0 on both halves (yellow ignored).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from vitjax import ground_control
from vitjax.classes import CLASS_ID, CLASS_NAMES

TASK_WEIGHTS = {
    "lane": {"yellow-lane": 3.0, "white-lane": 1.5},
    "obstacles": {"white-lane": 1.5, "duckiebot": 1.5, "duck": 2.0, "sign": 1.0},
}
# Lane following: which classes count on which half (the other line on a half is the robot's own lane edge
# seen across the centre, not something to steer away from).
LANE_LEFT_ONLY = ("yellow-lane",)
LANE_RIGHT_ONLY = ("white-lane",)
FORMS = ("proportional", "integrating", "ground")
DEFAULT_ASPECT = 4 / 3  # the Duckiebot's and the simulator's camera frames (640x480, 320x240)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static controller settings; hashable so they can travel as a jit static argument."""

    task: str = "lane"
    form: str = "proportional"
    v: float = 0.22  # m/s, the deployed agent's 0.2..0.25
    omega_max: float = 6.0  # rad/s
    roi_start: float = 5 / 8  # fraction of the image height where the region of interest begins
    display: int = 480  # the deployed agent's display resolution (pixels per side)
    cell_weight: float = 0.01  # per display pixel: -0.01 left, +0.01 right
    steer_max: float = 300.0
    gamma: float = 0.05  # integrating form: rad/s per weighted patch and frame
    hand_stop_pixels: int = 10_000
    ground: ground_control.GroundParams = ground_control.GroundParams()  # form "ground" only

    def __post_init__(self):
        if self.task not in TASK_WEIGHTS:
            raise ValueError(f"task must be one of {sorted(TASK_WEIGHTS)}, got {self.task!r}")
        if self.form not in FORMS:
            raise ValueError(f"form must be one of {', '.join(map(repr, FORMS))}, got {self.form!r}")

    def class_weights(self, half: str) -> tuple[float, ...]:
        """Weight per class id on the 'left' or 'right' half."""
        weights = dict(TASK_WEIGHTS[self.task])
        if self.task == "lane":
            drop = LANE_RIGHT_ONLY if half == "left" else LANE_LEFT_ONLY
            for name in drop:
                weights.pop(name, None)
        return tuple(float(weights.get(name, 0.0)) for name in CLASS_NAMES)


def _coverage(n_cells: int, display: int, start: float, stop: float) -> np.ndarray:
    """Fraction of each of n_cells (spanning `display` pixels) inside display pixels [start, stop)."""
    size = display / n_cells
    lo = np.arange(n_cells) * size
    return (np.clip(np.minimum(lo + size, stop) - np.maximum(lo, start), 0, None) / size).astype(np.float32)


def region_coverage(gh: int, gw: int, config: ControllerConfig):
    """numpy float32 (rows (gh, 1), left_cols (1, gw), right_cols (1, gw)) for a (gh, gw) patch grid.

    The deployed agent worked on the class map upsampled to display x display pixels; each factor is the
    fraction of a patch's display pixels inside the region of interest (rows from int(roi_start * display)
    down) and inside the half (columns < display/2 or >= display/2). numpy, so that a numpy controller (the
    PyTorch pipeline of nav/bench/pipelines.py) shares these maths with `navigation_masks`."""
    d = config.display
    rows = _coverage(gh, d, int(config.roi_start * d), d)[:, None]
    left_cols = _coverage(gw, d, 0, d / 2)[None, :]
    right_cols = _coverage(gw, d, d / 2, d)[None, :]
    return rows, left_cols, right_cols


def navigation_masks(class_map, config: ControllerConfig):
    """(gh, gw) int class map -> (left, right) weighted masks (gh, gw) float32: a patch's entry is its class
    weight times its `region_coverage` in the region of interest and the half."""
    gh, gw = class_map.shape[-2:]
    rows, left_cols, right_cols = region_coverage(gh, gw, config)
    ids = jnp.clip(class_map, 0, len(CLASS_NAMES) - 1)
    valid = class_map >= 0
    wl = jnp.where(valid, jnp.asarray(config.class_weights("left"), jnp.float32)[ids], 0.0)
    wr = jnp.where(valid, jnp.asarray(config.class_weights("right"), jnp.float32)[ids], 0.0)
    return wl * rows * left_cols, wr * rows * right_cols


def initial_state(config: ControllerConfig | None = None):
    """The controller state of a new episode: phi () float32 = 0 for the authors' forms (the integrating form's
    steering state), the ground form's (STATE,) vector for "ground"."""
    if config is not None and config.form == "ground":
        return ground_control.initial_state(config.ground)
    return jnp.zeros((), jnp.float32)


def with_elapsed(phi, seconds: float, config: ControllerConfig):
    """phi told that the previous command acted `seconds` before the next frame: the ground form moves its lane
    model that far (ground_control.with_elapsed); the authors' forms count frames, not time (phi unchanged)."""
    if config.form == "ground":
        return ground_control.with_elapsed(phi, seconds)
    return phi


def steer(class_map, phi, config: ControllerConfig, aspect: float = DEFAULT_ASPECT):
    """(phi_next, out) for one frame. class_map (gh, gw) int; phi as `initial_state(config)` (used by the
    integrating and ground forms, passed through by the proportional one); aspect: the camera frame's width /
    height (the ground form projects through it). out: left, right masks, left_energy, right_energy
    (non-negative sums in display-pixel units for the proportional form, patch units for the others), steer,
    v, omega, hand_pixels; the ground form adds lane_model, obstacle_ahead_m, obstacle_other_m, passing."""
    gh, gw = class_map.shape[-2:]
    pixels_per_cell = (config.display / gh) * (config.display / gw)
    hand_pixels = jnp.sum(class_map == CLASS_ID["hand"]) * pixels_per_cell
    hand = hand_pixels > config.hand_stop_pixels
    if config.form == "ground":
        phi_next, out = ground_control.step(class_map, phi, config.ground, config.v, config.omega_max, aspect,
                                            objects=config.task == "obstacles")  # lane following: lines only
        out["v"] = jnp.where(hand, 0.0, out["v"]).astype(jnp.float32)
        out["omega"] = jnp.where(hand, 0.0, out["omega"]).astype(jnp.float32)
        out["hand_pixels"] = hand_pixels
        return phi_next.at[4].set(out["v"]).at[5].set(out["omega"]), out
    left, right = navigation_masks(class_map, config)
    if config.form == "proportional":
        left_e = jnp.sum(left) * pixels_per_cell * config.cell_weight
        right_e = jnp.sum(right) * pixels_per_cell * config.cell_weight
        s = right_e - left_e
        # One multiply by a host constant: a divide-then-multiply is reassociated differently by XLA depending
        # on what it is fused with, so the fused per-frame step and a separate call could differ by an ulp.
        omega = jnp.sign(s) * jnp.minimum(jnp.abs(s), config.steer_max) * (config.omega_max / config.steer_max)
        phi_next = jnp.asarray(phi, jnp.float32)
    else:
        left_e, right_e = jnp.sum(left), jnp.sum(right)
        s = right_e - left_e  # sum(P * M)
        phi_next = jnp.asarray(phi, jnp.float32) - config.gamma * s
        omega = jnp.clip(-phi_next, -config.omega_max, config.omega_max)
    v = jnp.where(hand, 0.0, config.v)
    out = {
        "left": left,
        "right": right,
        "left_energy": left_e,
        "right_energy": right_e,
        "steer": s,
        "v": v.astype(jnp.float32),
        "omega": omega.astype(jnp.float32),
        "hand_pixels": hand_pixels,
    }
    return phi_next, out
