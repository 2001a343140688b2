"""HSV line-detection baseline, standing for the Duckietown stack, driving the SAME potential-field controller.

    from nav.closedloop.hsv_baseline import HsvPolicy
    policy = HsvPolicy(task="lane", resolution=480)     # dt-core's HSV ranges (default)
    v, omega, out = policy(frame)                      # frame (H, W, 3) uint8 RGB; out["class_map"] (60, 60)

What it is: dt-core's line detector colour ranges (OpenCV HSV, H in 0..180), not its ground projection,
lane filter and PID. Per frame: resize to R x R (cv2 INTER_LINEAR, as the ViT input), HSV threshold into
white / yellow pixel masks, then a patch of the (R/8, R/8) grid is a line when at least `min_fraction` of
its 64 pixels are (yellow wins where both reach it: yellow is the rarer, thinner line), and that class map
goes through vitjax.controller.steer exactly as the ViT's would.

Ranges: "dt-core" = white [0,0,150]-[180,100,255], yellow [25,140,100]-[45,255,255] (dt-core's defaults).
Measured on vitjax_loop frames (320x240, 12 lane poses, simulator labels as truth): the sim's yellow has
hue 25..29 (5th..95th pct), so dt-core's hue range fits, but saturation 82..231 and value 104..224: far
dashes are dull, and dt-core's S >= 140 keeps 59 % of yellow pixels; the grass (hue ~25..45, saturated)
also passes the yellow range off the road. "sim" is a documented sim-tuned variant, NOT dt-core's:
yellow S >= 80 (keeps the dull dashes); white unchanged.

The measurement above (detection quality against the simulator's labels) is nav/closedloop/hsv_check.py:
    python -m nav.closedloop.hsv_check --check [--ranges dt-core|sim] [--resolution 480] [--poses 12]
"""
from __future__ import annotations

import cv2
import jax
import numpy as np

from vitjax import controller
from vitjax.classes import CLASS_ID
from vitjax.resolution import check_resolution

RANGES = {  # name -> {class: (low HSV, high HSV)}, OpenCV scale (H 0..180, S and V 0..255)
    "dt-core": {"white-lane": ((0, 0, 150), (180, 100, 255)), "yellow-lane": ((25, 140, 100), (45, 255, 255))},
    "sim": {"white-lane": ((0, 0, 150), (180, 100, 255)), "yellow-lane": ((25, 80, 100), (45, 255, 255))},
}
_steer = jax.jit(controller.steer, static_argnums=2)


def pixel_masks(frame: np.ndarray, ranges: str = "dt-core") -> dict[str, np.ndarray]:
    """(H, W, 3) uint8 RGB -> {'white-lane', 'yellow-lane'}: (H, W) bool."""
    hsv = cv2.cvtColor(frame, cv2.COLOR_RGB2HSV)
    return {name: cv2.inRange(hsv, np.array(lo), np.array(hi)) > 0 for name, (lo, hi) in RANGES[ranges].items()}


def patch_fractions(mask: np.ndarray, patch: int = 8) -> np.ndarray:
    """(H, W) bool -> (H/patch, W/patch) float: the fraction of each patch's pixels that are set."""
    h, w = mask.shape
    return mask.reshape(h // patch, patch, w // patch, patch).mean(axis=(1, 3))


def class_map(frame: np.ndarray, resolution: int = 480, ranges: str = "dt-core",
              min_fraction: float = 0.25) -> np.ndarray:
    """(H, W, 3) uint8 RGB at any size -> (R/8, R/8) int32 class map (0 background, 1 yellow, 2 white)."""
    if frame.shape[:2] != (resolution, resolution):
        frame = cv2.resize(frame, (resolution, resolution), interpolation=cv2.INTER_LINEAR)
    masks = pixel_masks(frame, ranges)
    fy, fw = patch_fractions(masks["yellow-lane"]), patch_fractions(masks["white-lane"])
    out = np.zeros(fy.shape, np.int32)
    out[fw >= min_fraction] = CLASS_ID["white-lane"]
    out[(fy >= min_fraction) & (fy >= fw)] = CLASS_ID["yellow-lane"]
    return out


class HsvPolicy:
    """The baseline as a policy: reset(), __call__(frame) -> (v, omega, out) (see nav/robot/policy.py)."""

    name = "hsv"

    def __init__(self, task: str = "lane", resolution: int = 480, ranges: str = "dt-core",
                 min_fraction: float = 0.25, **controller_args):
        if ranges not in RANGES:
            raise ValueError(f"ranges must be one of {sorted(RANGES)}, got {ranges!r}")
        check_resolution(resolution)
        self.resolution, self.ranges, self.min_fraction = int(resolution), ranges, float(min_fraction)
        self.config = controller.ControllerConfig(task=task, **controller_args)
        self.reset()

    def reset(self) -> None:
        self.phi = np.float32(0.0)

    def __call__(self, frame: np.ndarray):
        cmap = class_map(frame, self.resolution, self.ranges, self.min_fraction)
        self.phi, out = _steer(cmap, self.phi, self.config)
        out = {k: np.asarray(v) for k, v in out.items()}
        out["class_map"] = cmap
        return float(out["v"]), float(out["omega"]), out


def patch_labels(labels: np.ndarray, resolution: int, min_fraction: float = 0.25) -> np.ndarray:
    """(H, W) simulator label map -> (R/8, R/8) ground truth by the detector's own rule: resized nearest
    to R x R, a patch is a line when at least min_fraction of its pixels are (yellow wins ties)."""
    lab = cv2.resize(labels, (resolution, resolution), interpolation=cv2.INTER_NEAREST)
    fy = patch_fractions(lab == CLASS_ID["yellow-lane"])
    fw = patch_fractions(lab == CLASS_ID["white-lane"])
    out = np.zeros(fy.shape, np.int32)
    out[fw >= min_fraction] = CLASS_ID["white-lane"]
    out[(fy >= min_fraction) & (fy >= fw)] = CLASS_ID["yellow-lane"]
    return out
