"""What drives the robot: a policy maps one camera frame to one wheel command.

    policy = vit_policy(vitjax.load("runs/cpu"), task="lane", resolution=240)
    v, omega, out = policy(frame)          # frame (H, W, 3) uint8 RGB; out: class map, masks, energies
    policy.reset()                         # new episode: controller state back to 0
    policy.held(0.067)                     # optional: the next frame comes 0.067 s after the last one

Every driver (the robot loop, closed-loop evaluation, the HSV baseline) speaks this interface, so the same
harness runs any of them. v is m/s, omega rad/s, positive omega turns left (Duckietown). A driver that reads
its pose rather than the camera (the harness's privileged yardstick) sets `reads_camera = False`, and the
closed-loop harness then steps the simulator without rendering frames (it passes None). A driver whose state
moves with time has `held(seconds)`; the harness and the robot loop call it, when it exists, before each frame with
the time since the previous one, driven under its last command (a slow model's command acts several periods).
"""

from __future__ import annotations

import numpy as np

from vitjax import nav


class VitPolicy:
    """The ViT segmenter + potential-field controller, one compiled call per frame (vitjax.nav.step)."""

    name = "vit"

    def __init__(self, pilot: nav.Pilot):
        self.pilot = pilot
        self.phi = nav.initial_state(self.pilot)

    def reset(self) -> None:
        self.phi = nav.initial_state(self.pilot)

    def held(self, seconds: float) -> None:
        self.phi = nav.with_elapsed(self.pilot, self.phi, seconds)

    def __call__(self, frame: np.ndarray):
        self.phi, out = nav.step(self.pilot, frame, self.phi)
        return float(out["v"]), float(out["omega"]), out


def vit_policy(model, task: str = "lane", resolution: int | None = None, **controller_args) -> VitPolicy:
    return VitPolicy(nav.pilot(model, task=task, resolution=resolution, **controller_args))
