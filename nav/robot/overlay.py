"""An overlay video of what the robot saw and did: frame | class map | left/right masks, with the command.

    rec = OverlayRecorder("runs/drive.mp4", fps=15)
    rec(frame, out, v, omega)    # the robot loop's on_frame hook
    rec.close()
"""

from __future__ import annotations

import cv2
import numpy as np

from vitjax.classes import voc_colormap

TILE = 240  # pixels per panel side


def _panel(rgb_small: np.ndarray) -> np.ndarray:
    return cv2.resize(rgb_small, (TILE, TILE), interpolation=cv2.INTER_NEAREST)


def compose(frame: np.ndarray, out: dict, v: float, omega: float) -> np.ndarray:
    """(TILE, 3 * TILE, 3) BGR image: camera frame, class map (VOC colours), masks (left blue, right red)."""
    cam = cv2.resize(frame, (TILE, TILE), interpolation=cv2.INTER_AREA)
    classes = _panel(voc_colormap()[np.asarray(out["class_map"]).clip(0, 255)])
    left, right = np.asarray(out["left"]), np.asarray(out["right"])
    scale = max(float(left.max(initial=0)), float(right.max(initial=0)), 1e-6)
    masks = np.zeros((*left.shape, 3), np.uint8)
    masks[..., 2] = (255 * left / scale).astype(np.uint8)  # RGB: blue = left
    masks[..., 0] = (255 * right / scale).astype(np.uint8)  # red = right
    img = np.concatenate([cam, classes, _panel(masks)], axis=1)
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    text = f"v {v:.2f}  omega {omega:+.2f}  L {float(out['left_energy']):.1f} R {float(out['right_energy']):.1f}"
    cv2.putText(bgr, text, (6, TILE - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    x0 = TILE // 2
    x1 = int(x0 - np.clip(omega / 6.0, -1, 1) * TILE / 2)  # arrow: positive omega (left turn) points left
    cv2.arrowedLine(bgr, (x0, TILE - 30), (x1, TILE - 30), (0, 255, 255), 2)
    return bgr


class OverlayRecorder:
    def __init__(self, path, fps: float):
        self.path = str(path)
        self.fps = fps
        self.writer = None

    def __call__(self, frame, out, v, omega):
        img = compose(frame, out, v, omega)
        if self.writer is None:
            fourcc = cv2.VideoWriter_fourcc(*"mp4v")
            self.writer = cv2.VideoWriter(self.path, fourcc, self.fps, (img.shape[1], img.shape[0]))
            if not self.writer.isOpened():
                raise OSError(f"cannot write video {self.path}")
        self.writer.write(img)

    def close(self):
        if self.writer is not None:
            self.writer.release()
