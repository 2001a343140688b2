"""dt-core's histogram lane filter: a belief over (d, phi), moved by the commanded (v, omega), sharpened by
votes of the ground-projected line segments.

    from nav.closedloop.dtcore.lane_filter import LaneFilter
    lf = LaneFilter()                               # dt-core's lane_filter_node/default.yaml
    lf.predict(dt, v, omega)                        # the last command, applied for dt seconds
    lf.update(points, colors)                       # points (N, 2, 2) ground end points (x fwd, y left, m)
    d, phi = lf.estimate()                          # lateral offset (m, > 0 = left of the lane centre),
                                                    # heading (rad, > 0 = turned left of the lane)

Facts from github.com/duckietown/dt-core (branch daffy), packages/lane_filter:
- config/lane_filter_node/default.yaml: mean_d_0 0, mean_phi_0 0, sigma_d_0 0.1, sigma_phi_0 0.1 (used as
  VARIANCES: cov_0 = diag(sigma_d_0, sigma_phi_0)), delta_d 0.02, delta_phi 0.1, d_min -0.15, d_max 0.3,
  phi_min -1.5, phi_max 1.5, linewidth_white 0.05, linewidth_yellow 0.025, lanewidth 0.23, min_max 0.1,
  sigma_d_mask 1.0, sigma_phi_mask 2.0 (cells), range_est 0.33 (range_min, range_max, cov_v are unused).
- include/lane_filter/lane_filter.py (LaneFilterHistogram): the grid is np.mgrid[d_min:d_max:delta_d,
  phi_min:phi_max:delta_phi] (23 x 30 cells; the values are the cells' lower edges); the initial belief is
  the normal pdf on it. predict(dt, v, w): every cell with belief moves to the cell holding
  (d + v dt sin(phi), phi + w dt) (floor of the offset from d_min, phi_min over the cell size; targets out of
  the grid are dropped), then a Gaussian blur (sigma 1 x 2 cells, zeros outside) and normalisation (skipped if
  nothing is left). update(segments): red and segments with an end behind the robot (x < 0) are dropped, and
  only those whose midpoint is within 0 < r < range_est of the robot vote; each casts one vote (generateVote:
  d from the segment's normal offset, phi = arcsin of its direction's y, corrected by colour, by which edge of
  the line it is, told by the end points' order, and by the line widths) into its cell if inside the grid;
  the vote histogram, normalised, multiplies the belief (replaces it if the product is all zero). The
  estimate is the centre of the argmax cell; in_lane = max belief > min_max.
- src/lane_filter_node.py: per segment list, predict with the last car_cmd over the time since the last
  update (none before the first command), then update, then publish the estimate.
Kept as dt-core has it: the motion starts from the cells' lower edges and is floored, so a step shorter than a
cell moves the belief one whole cell when it is negative and not at all when it is positive (at 30 Hz any
omega < 0 shifts phi by -0.1 rad per frame); and the prediction uses the commanded (v, omega), not the
motion the wheels produce (in the simulator ~0.70 v and ~0.44 omega, sim/client.py).
One deliberate difference: the grid values d_min + i delta_d are not exact in floating point (-0.15 + 0.02
is 0.0199999.. above -0.15), so dt-core's floor sends cell 1 to cell 0 even when the robot does not move; the
index here is floored with a 1e-9 cell tolerance, so zero motion leaves the belief where it is.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from nav.closedloop.dtcore.line_detector import COLOR_ID


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    """dt-core's lane_filter_histogram_configuration (lane_filter_node/default.yaml)."""

    mean_d_0: float = 0.0
    mean_phi_0: float = 0.0
    sigma_d_0: float = 0.1
    sigma_phi_0: float = 0.1
    delta_d: float = 0.02
    delta_phi: float = 0.1
    d_max: float = 0.3
    d_min: float = -0.15
    phi_min: float = -1.5
    phi_max: float = 1.5
    linewidth_white: float = 0.05
    linewidth_yellow: float = 0.025
    lanewidth: float = 0.23
    min_max: float = 0.1
    sigma_d_mask: float = 1.0
    sigma_phi_mask: float = 2.0
    range_est: float = 0.33
    range_est_min: float = 0.0


def gaussian_blur_matrix(n: int, sigma: float, truncate: float = 4.0) -> np.ndarray:
    """(n, n) matrix M with M @ x = x blurred by a normalised Gaussian of `sigma` cells, zeros outside
    (scipy.ndimage.gaussian_filter's kernel: radius int(truncate * sigma + 0.5), mode 'constant')."""
    r = int(truncate * sigma + 0.5)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    m = np.zeros((n, n))
    for off in range(-r, r + 1):
        m += np.eye(n, k=off) * k[off + r]
    return m


def segment_votes(points: np.ndarray, colors: np.ndarray, config: FilterConfig) -> tuple[np.ndarray, np.ndarray]:
    """dt-core's generateVote for every segment: (N, 2, 2) ground end points, (N,) colour ids (WHITE or
    YELLOW) -> (d, phi) of the robot each segment implies, (N,) each."""
    c = config
    p1, p2 = points[:, 0], points[:, 1]
    t = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    n = np.column_stack([-t[:, 1], t[:, 0]])  # the direction turned left
    d = ((n * p1).sum(1) + (n * p2).sum(1)) / 2  # offset of the segment's line to the left of the robot
    phi = np.arcsin(np.clip(t[:, 1], -1.0, 1.0))
    receding = p1[:, 0] > p2[:, 0]  # the ends run towards the robot: set by the detector's end ordering
    white, yellow = colors == COLOR_ID["WHITE"], colors == COLOR_ID["YELLOW"]
    # White (right of the lane): receding = its outer (right) edge; approaching = its inner edge.
    d_white = np.where(receding, d - c.linewidth_white, -d) - c.lanewidth / 2
    phi_white = np.where(receding, phi, -phi)
    # Yellow (left of the lane): approaching = its outer (left) edge; receding = its inner edge.
    d_yellow = c.lanewidth / 2 - np.where(~receding, d - c.linewidth_yellow, -d)
    phi_yellow = np.where(~receding, -phi, phi)
    return np.where(white, d_white, np.where(yellow, d_yellow, d)), \
        np.where(white, phi_white, np.where(yellow, phi_yellow, phi))


class LaneFilter:
    """LaneFilterHistogram without ROS: initialize(), predict(dt, v, w), update(points, colors), estimate()."""

    def __init__(self, config: FilterConfig | None = None):
        self.config = c = config or FilterConfig()
        self.d, self.phi = np.mgrid[c.d_min:c.d_max:c.delta_d, c.phi_min:c.phi_max:c.delta_phi]
        self._blur_d = gaussian_blur_matrix(self.d.shape[0], c.sigma_d_mask)
        self._blur_phi = gaussian_blur_matrix(self.d.shape[1], c.sigma_phi_mask)
        self.initialize()

    def initialize(self) -> None:
        """Belief = the normal pdf N((mean_d_0, mean_phi_0), diag(sigma_d_0, sigma_phi_0)) at the grid values."""
        c = self.config
        q = (self.d - c.mean_d_0) ** 2 / c.sigma_d_0 + (self.phi - c.mean_phi_0) ** 2 / c.sigma_phi_0
        self.belief = np.exp(-0.5 * q) / (2 * math.pi * math.sqrt(c.sigma_d_0 * c.sigma_phi_0))

    def _cell(self, d, phi):
        """Cell indices of (d, phi) and whether they lie in the grid (dt-core: strict outside test)."""
        c = self.config
        inside = (d <= c.d_max) & (d >= c.d_min) & (phi >= c.phi_min) & (phi <= c.phi_max)
        i = np.floor((d - c.d_min) / c.delta_d + 1e-9).astype(int)
        j = np.floor((phi - c.phi_min) / c.delta_phi + 1e-9).astype(int)
        inside &= (i >= 0) & (i < self.d.shape[0]) & (j >= 0) & (j < self.d.shape[1])
        return i, j, inside

    def predict(self, dt: float, v: float, w: float) -> None:
        """Move the belief by the motion model d' = d + v dt sin(phi), phi' = phi + w dt, then blur."""
        c = self.config
        i, j, inside = self._cell(self.d + v * dt * np.sin(self.phi), self.phi + w * dt)
        keep = inside & (self.belief > 0)
        moved = np.zeros_like(self.belief)
        np.add.at(moved, (i[keep], j[keep]), self.belief[keep])
        smooth = self._blur_d @ moved @ self._blur_phi.T
        total = smooth.sum()
        if total > 0:
            self.belief = smooth / total

    def prepare(self, points: np.ndarray, colors: np.ndarray) -> np.ndarray:
        """Boolean mask of the segments that vote: white or yellow, both ends ahead, midpoint in range."""
        c = self.config
        points = np.asarray(points, float).reshape(-1, 2, 2)
        ok = np.isin(colors, (COLOR_ID["WHITE"], COLOR_ID["YELLOW"])) & np.isfinite(points).all(axis=(1, 2))
        ok &= (points[:, 0, 0] >= 0) & (points[:, 1, 0] >= 0)
        ok &= np.linalg.norm(points[:, 1] - points[:, 0], axis=1) > 0
        r = np.linalg.norm(points.mean(axis=1), axis=1)
        return ok & (r < c.range_est) & (r > c.range_est_min)

    def measurement_likelihood(self, points, colors) -> np.ndarray | None:
        """Normalised vote histogram of the segments that vote, or None when no vote lands in the grid."""
        points, colors = np.asarray(points, float).reshape(-1, 2, 2), np.asarray(colors).reshape(-1)
        use = self.prepare(points, colors)
        votes = np.zeros_like(self.belief)
        if use.any():
            d, phi = segment_votes(points[use], colors[use], self.config)
            i, j, inside = self._cell(d, phi)
            np.add.at(votes, (i[inside], j[inside]), 1.0)
        total = votes.sum()
        return votes / total if total > 0 else None

    def update(self, points, colors) -> None:
        """Multiply the belief by the segments' vote histogram (take the histogram if the product is 0)."""
        ml = self.measurement_likelihood(points, colors)
        if ml is None:
            return
        product = self.belief * ml
        total = product.sum()
        self.belief = ml if total == 0 else product / total

    def estimate(self) -> tuple[float, float]:
        """(d, phi) at the centre of the most believed cell."""
        c = self.config
        i, j = np.unravel_index(np.argmax(self.belief), self.belief.shape)
        return c.d_min + (i + 0.5) * c.delta_d, c.phi_min + (j + 0.5) * c.delta_phi

    def in_lane(self) -> bool:
        return bool(self.belief.max() > self.config.min_max)
