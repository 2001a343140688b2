"""dt-core's line detector: colour ranges in HSV, Canny edges, HoughLinesP segments and their normals.

    from nav.closedloop.dtcore.line_detector import LineDetector
    det = LineDetector()                      # dt-core's defaults (160x120 input, top 40 rows cut)
    found = det.detect(frame)                 # frame (H, W, 3) uint8 RGB
    found["WHITE"].lines                      # (N, 4) x1, y1, x2, y2 in [0, 1] of the whole frame
    found["WHITE"].normals                    # (N, 2) unit normals, pointing off the painted line

Facts from github.com/duckietown/dt-core (branch daffy):
- packages/line_detector/config/line_detector_node/default.yaml: img_size [120, 160], top_cutoff 40; colours
  WHITE [0,0,150]-[180,100,255], YELLOW [25,140,100]-[45,255,255], RED [0,140,100]-[15,255,255] or
  [165,140,100]-[180,255,255] (OpenCV HSV, H 0..180); canny_thresholds [80, 200], canny_aperture_size 3,
  dilation_kernel_size 3, hough_threshold 2, hough_min_line_length 3, hough_max_line_gap 1.
- config/line_detector_node/agent.yaml (the simulator-specific file): the same but YELLOW
  [14,100,80]-[35,255,255].
- src/line_detector_node.py: resize to img_size with INTER_NEAREST, drop the top_cutoff rows, detect, then
  normalise the end points: (x, y + top_cutoff) / (width, height) of img_size.
- include/line_detector/line_detector.py: HSV of the image; Canny on the colour image itself; per colour the
  inRange mask (OR over its ranges), dilated with a 3x3 ellipse; the Canny edges inside the mask go to
  HoughLinesP(rho 1, theta 1 degree). Normal of segment (x1, y1, x2, y2) of length L:
  n = ((y2 - y1) / L, (x1 - x2) / L), kept if the mask is set 3 px behind the centre (centre - 3 n, truncated
  to int, clipped to the image) and clear 3 px ahead (centre + 3 n), otherwise flipped: it points from the
  painted side to the unpainted one.
- The lane filter reads which edge of a line a segment is (inner or outer) from the ORDER of its end points
  (lane_filter.py, generateVote: p1.x > p2.x on the ground). The daffy LineDetector no longer orders them,
  but the 2017 detector of the same repository does (complete_image_pipeline/include/line_detector_2017/
  line_detector_hsv.py, _correctPixelOrdering: swap the ends where (x2-x1) n_y - (y2-y1) n_x > 0), and without
  it the edge, hence the vote, would depend on Hough's arbitrary direction. We keep that step.
Not reproduced: anti-instagram colour correction (dt-core applies it only once the anti_instagram node has
published thresholds; the simulator's colours are fixed).
The RGB frame is converted with COLOR_RGB2HSV (dt-core: BGR image, COLOR_BGR2HSV: the same HSV). Canny on a
3-channel image takes the strongest channel's gradient, so channel order does not change the edges.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

# dt-core's default.yaml colour ranges, OpenCV HSV (H 0..180). A colour is a list of (low, high) ranges.
COLORS = {
    "WHITE": [((0, 0, 150), (180, 100, 255))],
    "YELLOW": [((25, 140, 100), (45, 255, 255))],
    "RED": [((0, 140, 100), (15, 255, 255)), ((165, 140, 100), (180, 255, 255))],
}
# line_detector_node/agent.yaml, dt-core's simulator-specific file ("adding simulator specific line detection
# params", 2023): only yellow differs, [14,100,80]-[35,255,255], "Should fix the green regions being detected
# as yellow" (the simulator's grass passes the default yellow range).
AGENT_COLORS = dict(COLORS, YELLOW=[((14, 100, 80), (35, 255, 255))])
# duckietown_msgs/Segment colour ids, which the lane filter switches on.
COLOR_ID = {"WHITE": 0, "YELLOW": 1, "RED": 2}
IMG_SIZE = (120, 160)  # (height, width), dt-core's img_size
TOP_CUTOFF = 40  # rows dropped from the top after resizing (for IMG_SIZE; scaled with other heights)


@dataclasses.dataclass
class Detections:
    """One colour's segments: `lines` (N, 4) x1, y1, x2, y2 and `normals` (N, 2); `mask` the dilated colour
    mask of the cropped detector image. Lines are normalised to [0, 1] of the whole frame."""

    lines: np.ndarray
    normals: np.ndarray
    mask: np.ndarray


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """dt-core's line_detector_parameters and image preparation; img_height sets img_size (width = 4/3 of it)
    and scales top_cutoff with it (40 of 120 rows)."""

    img_height: int = IMG_SIZE[0]
    canny_thresholds: tuple = (80, 200)
    canny_aperture_size: int = 3
    dilation_kernel_size: int = 3
    hough_threshold: int = 2
    hough_min_line_length: int = 3
    hough_max_line_gap: int = 1

    @property
    def img_size(self) -> tuple[int, int]:
        return self.img_height, int(round(self.img_height * IMG_SIZE[1] / IMG_SIZE[0]))

    @property
    def top_cutoff(self) -> int:
        return int(round(self.img_height * TOP_CUTOFF / IMG_SIZE[0]))


def color_mask(hsv: np.ndarray, ranges) -> np.ndarray:
    """(H, W, 3) HSV uint8 -> (H, W) uint8 0/255: pixels inside any of the ranges."""
    out = np.zeros(hsv.shape[:2], np.uint8)
    for lo, hi in ranges:
        out |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
    return out


def segment_normals(mask: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """(N, 4) float lines -> (N, 2) unit normals, oriented off the painted side by probing `mask` 3 px
    either side of each segment's centre (dt-core's findNormal)."""
    length = np.hypot(lines[:, 2] - lines[:, 0], lines[:, 3] - lines[:, 1])[:, None]
    n = np.column_stack([lines[:, 3] - lines[:, 1], lines[:, 0] - lines[:, 2]]) / length
    centre = (lines[:, 0:2] + lines[:, 2:4]) / 2
    h, w = mask.shape

    def probe(p):
        x = np.clip(p[:, 0].astype(int), 0, w - 1)  # astype(int) truncates towards zero, as dt-core's
        y = np.clip(p[:, 1].astype(int), 0, h - 1)
        return mask[y, x] > 0

    off_line = probe(centre - 3.0 * n) & ~probe(centre + 3.0 * n)
    return n * np.where(off_line, 1.0, -1.0)[:, None]


def order_by_normal(lines: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Swap the end points of the segments whose direction and normal have a positive cross product, so that
    the normal always lies on the same side of the direction (the 2017 detector's pixel ordering)."""
    cross = (lines[:, 2] - lines[:, 0]) * normals[:, 1] - (lines[:, 3] - lines[:, 1]) * normals[:, 0]
    out = lines.copy()
    out[cross > 0] = lines[cross > 0][:, [2, 3, 0, 1]]
    return out


class LineDetector:
    """The line_detector node for one frame at a time (no ROS): detect(frame) -> {colour: Detections}."""

    def __init__(self, config: DetectorConfig | None = None, colors: dict | None = None):
        self.config = config or DetectorConfig()
        self.colors = dict(COLORS if colors is None else colors)
        k = self.config.dilation_kernel_size
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))

    def prepare(self, frame: np.ndarray) -> np.ndarray:
        """Resize to img_size (INTER_NEAREST) and drop the top rows, as the node does before detecting."""
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise TypeError(f"need an (H, W, 3) uint8 RGB frame, got {frame.shape} {frame.dtype}")
        h, w = self.config.img_size
        if frame.shape[:2] != (h, w):
            frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_NEAREST)
        return frame[self.config.top_cutoff:]

    def detect_prepared(self, image: np.ndarray) -> dict[str, Detections]:
        """Segments of every colour in an already prepared (cropped) RGB image, in its own pixels."""
        c = self.config
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
        edges = cv2.Canny(image, c.canny_thresholds[0], c.canny_thresholds[1], apertureSize=c.canny_aperture_size)
        out = {}
        for name, ranges in self.colors.items():
            mask = cv2.dilate(color_mask(hsv, ranges), self._kernel)
            found = cv2.HoughLinesP(cv2.bitwise_and(mask, edges), rho=1, theta=np.pi / 180,
                                    threshold=c.hough_threshold, minLineLength=c.hough_min_line_length,
                                    maxLineGap=c.hough_max_line_gap)
            lines = np.zeros((0, 4)) if found is None else found.reshape(-1, 4).astype(float)
            normals = segment_normals(mask, lines) if len(lines) else np.zeros((0, 2))
            if len(lines):
                lines = order_by_normal(lines, normals)
            out[name] = Detections(lines=lines, normals=normals, mask=mask)
        return out

    def detect(self, frame: np.ndarray) -> dict[str, Detections]:
        """(H, W, 3) uint8 RGB frame -> {colour: Detections} with lines normalised to [0, 1] of the frame."""
        found = self.detect_prepared(self.prepare(frame))
        h, w = self.config.img_size
        shift = np.array([0.0, self.config.top_cutoff, 0.0, self.config.top_cutoff])
        scale = np.array([1.0 / w, 1.0 / h, 1.0 / w, 1.0 / h])
        for det in found.values():
            det.lines = (det.lines + shift) * scale
        return found
