"""Perfect perception: the simulator's own label render as the class map, driving our controller (any form).

    from nav.closedloop.label_driver import LabelPolicy
    policy = LabelPolicy(sim, ControllerConfig(task="obstacles", form="ground"), resolution=240)
    result = harness.evaluate(policy, "obstacles", sim=sim)           # the same simulator the labels come from
    v, omega, out = policy(frame)                                      # the frame only gives the aspect ratio

    python -m nav.evaluate --baseline labels --controller ground --scene obstacles --laps 5

What it is for: a controller judged apart from perception. Its class map is what a perfect segmenter would
give, patch by patch by the training targets' rule (nearest at the patch centres of the R x R resize,
train/datasets/augment.targets), so a row of this driver is the controller's own ceiling, and a ViT row below
it is perception's share. Tuning the ground form's parameters on the training maps uses it; it is not a
competitor (it reads the simulator's truth).
"""
from __future__ import annotations

import cv2
import jax
import numpy as np

from vitjax import controller
from vitjax.resolution import check_resolution

_steer = jax.jit(controller.steer, static_argnums=(2, 3))


def grid_classes(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) label map -> `shape` (gh, gw) int32: the label at each cell's centre (the training targets' rule,
    train/datasets/augment.targets; 255 = ignore becomes -1, which the controller counts as nothing)."""
    out = cv2.resize(labels.astype(np.int16), shape[::-1], interpolation=cv2.INTER_NEAREST_EXACT).astype(np.int32)
    out[out == 255] = -1
    return out


def patch_classes(labels: np.ndarray, resolution: int, patch: int = 8) -> np.ndarray:
    """(H, W) label map -> (R/8, R/8) int32 class map of a perfect segmenter at input resolution R."""
    return grid_classes(labels, (resolution // patch, resolution // patch))


class LabelPolicy:
    """The simulator's labels -> controller.steer; speaks nav/robot/policy.py's interface."""

    name = "labels"

    def __init__(self, sim, config: controller.ControllerConfig, resolution: int = 240):
        check_resolution(resolution)
        self.sim, self.config, self.resolution = sim, config, int(resolution)
        self.reset()

    def reset(self) -> None:
        self.phi = controller.initial_state(self.config)

    def held(self, seconds: float) -> None:
        self.phi = controller.with_elapsed(self.phi, seconds, self.config)

    def __call__(self, frame: np.ndarray):
        cmap = patch_classes(self.sim.labels(), self.resolution)
        aspect = frame.shape[1] / frame.shape[0]
        self.phi, out = _steer(cmap, self.phi, self.config, aspect)
        out = {k: np.asarray(v) for k, v in out.items()}
        out["class_map"] = cmap
        return float(out["v"]), float(out["omega"]), out
