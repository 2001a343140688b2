"""The camera on the ground: where a pixel (or a class-map patch) lies on the floor, in the robot's frame.

    from vitjax import camera
    h_inv = camera.ground_to_pixel_homography(640, 480)   # [u, v, 1] ~ h_inv [x, y, 1]
    x, y = camera.patch_ground_points(30, 30, aspect=4 / 3)   # (30, 30) m each, NaN above the horizon

Robot frame: x forward, y to the left, z up, origin on the ground below the wheel axle. The default camera is
gym-duckietown's (gym_duckietown/simulator.py, duckietown-gym-daffy 6.1.34, Simulator._render_img): the eye
CAMERA_FLOOR_DIST = 0.108 m above the floor and CAMERA_FORWARD_DIST = 0.066 m ahead of the axle, pitched down by
CAMERA_ANGLE = 19.15 degrees, gluPerspective(CAMERA_FOV_Y = 75, W / H): square pixels, principal point at the
image centre. A real Duckiebot's (rectified) camera or a domain-randomised one is another dict of the same keys.

Pixel convention: OpenCV's (integer coordinates are pixel centres); GL puts pixel i's centre at i + 0.5, so the
principal point is (W/2 - 0.5, H/2 - 0.5). numpy only: these are trace-time constants of the jitted controller.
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


def intrinsics(width: float, height: float, fov_y_deg: float) -> np.ndarray:
    """3x3 pinhole matrix of gluPerspective(fov_y, width / height) in OpenCV pixel coordinates."""
    f = (height / 2.0) / math.tan(math.radians(fov_y_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def ground_to_pixel_homography(width: float, height: float, camera: dict = SIM_CAMERA) -> np.ndarray:
    """H_inv: [u, v, 1] ~ H_inv [x, y, 1] for a ground point (x, y, 0) of the robot frame."""
    r = camera_rotation(camera["tilt_deg"])
    centre = np.array([camera["forward"], 0.0, camera["height"]])
    # p_cam = R (P - C) with P = (x, y, 0): the columns of R for x and y, and -R C for the constant.
    m = np.column_stack([r[:, 0], r[:, 1], -r @ centre])
    return intrinsics(width, height, camera["fov_y_deg"]) @ m


def pixel_to_ground(uv, width: float, height: float, camera: dict = SIM_CAMERA) -> np.ndarray:
    """(N, 2) pixel coordinates of a width x height image -> (N, 2) ground points (x forward, y left, m); NaN
    where the pixel's viewing ray does not go down (at or above the horizon)."""
    h_inv = ground_to_pixel_homography(width, height, camera)
    h = np.linalg.inv(h_inv)
    uv = np.column_stack([np.asarray(uv, float).reshape(-1, 2), np.ones(len(np.asarray(uv).reshape(-1, 2)))])
    p = uv @ h.T
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = p[:, :2] / p[:, 2:3]
    ray_up = (camera_rotation(camera["tilt_deg"]).T @ np.linalg.inv(intrinsics(width, height,
                                                                               camera["fov_y_deg"])))[2]
    xy[~(uv @ ray_up < 0)] = np.nan
    return xy


def patch_ground_points(gh: int, gw: int, aspect: float, camera: dict = SIM_CAMERA, row_offset: float = 0.5):
    """Ground points of a (gh, gw) class map of a camera frame with width / height `aspect`, resized (stretched)
    to the square network input: -> (x, y) numpy float32 arrays (gh, gw), NaN above the horizon. row_offset 0.5
    is each patch's centre, 1.0 its bottom edge (where an object standing on the floor touches it)."""
    height = float(gh * 8)  # any size of the right aspect: the projection is scale-free in pixels
    width = height * aspect
    rows = (np.arange(gh) + row_offset) * height / gh - 0.5  # OpenCV pixel coordinates of the patch point
    cols = (np.arange(gw) + 0.5) * width / gw - 0.5
    uu, vv = np.meshgrid(cols, rows)
    xy = pixel_to_ground(np.column_stack([uu.ravel(), vv.ravel()]), width, height, camera)
    return xy[:, 0].reshape(gh, gw).astype(np.float32), xy[:, 1].reshape(gh, gw).astype(np.float32)
