"""Ground projection: camera pixel <-> point on the ground plane in the robot frame, by a 3x3 homography.

    from nav.closedloop.dtcore.ground_projection import GroundProjector
    gp = GroundProjector(640, 480)                      # the simulated camera at 640x480
    xy = gp.pixel_to_ground([[319.5, 479.0]])           # (N, 2) metres: x forward, y left
    xy = gp.normalized_to_ground([[0.5, 1.0]])          # dt-core's segments are in [0, 1] x [0, 1]

What dt-core does (packages/ground_projection/src/ground_projection_node.py and
complete_image_pipeline/include/image_processing/ground_projection_geometry.py): a segment end point comes in
normalised image coordinates, is scaled to the camera's pixel size (vector2pixel), rectified, and mapped by the
extrinsic homography H: [a, b, c] = H [u, v, 1], ground point (a/c, b/c, 0). The robot frame has x forward,
y to the left and its origin on the ground below the wheel axle (the checkerboard offsets x_offset 0.191,
y_offset 0.093 of ground_projection_node/default.yaml are measured from there). On a Duckiebot H comes from a
checkerboard photo; the simulated camera has no calibration file, so H is built from the camera model of
vitjax/camera.py (gym-duckietown's: 0.108 m up, 0.066 m ahead of the axle, pitched down 19.15 degrees, 75 degrees
vertical field of view, principal point at the image centre); sim/server.py opens the simulator with
distortion=False unless asked, so rectification is the identity. A domain-randomised camera (other height / tilt /
fov) is passed as `camera`, the dict sim.client.SimClient.describe()["camera"] returns.
"""
from __future__ import annotations

import numpy as np

from vitjax.camera import SIM_CAMERA, camera_rotation, ground_to_pixel_homography, intrinsics  # noqa: F401


class GroundProjector:
    """dt-core's GroundProjectionGeometry for one camera size: H maps pixels to the ground, Hinv back."""

    def __init__(self, width: int, height: int, camera: dict | None = None):
        self.width, self.height = int(width), int(height)
        self.camera = dict(SIM_CAMERA if camera is None else camera)
        self.Hinv = ground_to_pixel_homography(self.width, self.height, self.camera)
        self.H = np.linalg.inv(self.Hinv)
        self.H /= self.H[2, 2]
        # Up-component of a pixel's viewing ray in the robot frame, linear in [u, v, 1].
        k_inv = np.linalg.inv(intrinsics(self.width, self.height, self.camera["fov_y_deg"]))
        self._ray_up = (camera_rotation(self.camera["tilt_deg"]).T @ k_inv)[2]

    def pixel_to_ground(self, uv) -> np.ndarray:
        """(N, 2) pixel coordinates -> (N, 2) ground points (x forward, y left, m). Pixels at or above the
        horizon have no ground point: NaN (dt-core does not check; its top_cutoff keeps them out)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        uv = np.column_stack([uv, np.ones(len(uv))])
        p = uv @ self.H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / p[:, 2:3]
        xy[~(uv @ self._ray_up < 0)] = np.nan  # the pixel's ray does not go down: no ground point
        return xy

    def ground_to_pixel(self, xy) -> np.ndarray:
        """(N, 2) ground points -> (N, 2) pixel coordinates (dt-core's ground2pixel)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        p = np.column_stack([xy, np.ones(len(xy))]) @ self.Hinv.T
        return p[:, :2] / p[:, 2:3]

    def normalized_to_ground(self, points) -> np.ndarray:
        """(N, 2) points in [0, 1] x [0, 1] of the image (dt-core's pixels_normalized) -> ground (vector2pixel,
        then pixel2ground)."""
        pts = np.asarray(points, float).reshape(-1, 2)
        return self.pixel_to_ground(pts * [self.width, self.height])
