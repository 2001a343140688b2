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
checkerboard photo; the simulated camera has no calibration file, so H is built here from the camera model
of gym-duckietown's Simulator._render_img (gym_duckietown/simulator.py, duckietown-gym-daffy 6.1.34):

- the eye is CAMERA_FLOOR_DIST = 0.108 m above the floor and CAMERA_FORWARD_DIST = 0.066 m ahead of cur_pos,
  the rotation centre (the modelview is glRotatef(CAMERA_ANGLE) * glTranslatef(0, 0, 0.066) * gluLookAt);
- it is pitched down by CAMERA_ANGLE = 19.15 degrees;
- gluPerspective(CAMERA_FOV_Y = 75, W / H): focal length f = (H / 2) / tan(37.5 deg) pixels, square pixels,
  principal point at the image centre;
- sim/server.py opens the simulator with distortion=False, so rectification is the identity.

Pixel convention: OpenCV's (integer coordinates are pixel centres, as Canny/Hough report them); GL puts pixel
i's centre at i + 0.5, so the principal point is (W/2 - 0.5, H/2 - 0.5). A domain-randomised camera (other
height / tilt / fov) is passed as `camera`, the dict sim.client.SimClient.describe()["camera"] returns.
"""
from __future__ import annotations

import math

import numpy as np

# gym_duckietown/simulator.py: CAMERA_FLOOR_DIST, CAMERA_ANGLE, CAMERA_FOV_Y, CAMERA_FORWARD_DIST.
# Same keys as the simulator server's meta()["camera"].
SIM_CAMERA = {"height": 0.108, "tilt_deg": 19.15, "fov_y_deg": 75.0, "forward": 0.066}


def camera_rotation(tilt_deg: float) -> np.ndarray:
    """Rows: the camera's x (right), y (down) and z (optical axis) in the robot frame (x fwd, y left, z up)."""
    t = math.radians(tilt_deg)
    return np.array([[0.0, -1.0, 0.0],
                     [-math.sin(t), 0.0, -math.cos(t)],
                     [math.cos(t), 0.0, -math.sin(t)]])


def intrinsics(width: int, height: int, fov_y_deg: float) -> np.ndarray:
    """3x3 pinhole matrix of gluPerspective(fov_y, width / height) in OpenCV pixel coordinates."""
    f = (height / 2.0) / math.tan(math.radians(fov_y_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def ground_to_pixel_homography(width: int, height: int, camera: dict = SIM_CAMERA) -> np.ndarray:
    """H_inv: [u, v, 1] ~ H_inv [x, y, 1] for a ground point (x, y, 0) of the robot frame."""
    r = camera_rotation(camera["tilt_deg"])
    centre = np.array([camera["forward"], 0.0, camera["height"]])
    # p_cam = R (P - C) with P = (x, y, 0): the columns of R for x and y, and -R C for the constant.
    m = np.column_stack([r[:, 0], r[:, 1], -r @ centre])
    return intrinsics(width, height, camera["fov_y_deg"]) @ m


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
