"""dt-core's lane follower (nav/closedloop/dtcore/): ground projection, line detector, lane filter, PI controller, policy.

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_dtcore.py
Expected values are worked out by hand from the camera geometry and dt-core's formulas (written next to each).
The simulator tests (160x120 camera, seconds of driving) need the simulator venv (`bash sim/setup.sh`);
without it they skip, saying so.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from nav.closedloop.dtcore import ground_projection as gpj
from nav.closedloop.dtcore import lane_controller as lc
from nav.closedloop.dtcore import lane_filter as lf
from nav.closedloop.dtcore import line_detector as ld
from nav.closedloop.dtcore.policy import DtCorePolicy
from sim import client as simclient

needs_sim = pytest.mark.skipif(not simclient.available(),
                               reason="simulator venv missing: run `bash sim/setup.sh`")
H_CAM, TILT, FOV, FWD = 0.108, math.radians(19.15), math.radians(75.0), 0.066
WHITE, YELLOW = ld.COLOR_ID["WHITE"], ld.COLOR_ID["YELLOW"]


# ---- ground projection -------------------------------------------------------------------------------------
def test_camera_constants_are_gym_duckietowns():
    assert gpj.SIM_CAMERA == {"height": 0.108, "tilt_deg": 19.15, "fov_y_deg": 75.0, "forward": 0.066}


def test_ground_projection_of_known_pixels():
    gp = gpj.GroundProjector(640, 480)
    f = 240 / math.tan(FOV / 2)  # 312.8 px
    cx, cy = 319.5, 239.5
    # The principal point looks down the optical axis, TILT below the horizon, from 0.108 m up and 0.066 m
    # ahead of the axle: x = 0.066 + 0.108 / tan(19.15 deg) = 0.3770 m.
    # The bottom image edge (row 479.5) is 37.5 deg further down: x = 0.066 + 0.108 / tan(56.65 deg) = 0.1371.
    # One focal length right of the centre the ray is z_cam + x_cam; it drops 0.108 m after h / sin(TILT)
    # (= 0.32923) along the axis, so it lands at x = 0.3770, y = -0.32923 (right is -y).
    got = gp.pixel_to_ground([[cx, cy], [cx, 479.5], [cx + f, cy]])
    np.testing.assert_allclose(got, [[0.37701, 0.0], [0.13708, 0.0], [0.37701, -0.32923]], atol=1e-5)
    np.testing.assert_allclose(got[0, 0], FWD + H_CAM / math.tan(TILT), atol=1e-12)
    np.testing.assert_allclose(got[2, 1], -H_CAM / math.sin(TILT), atol=1e-12)
    np.testing.assert_allclose(gp.ground_to_pixel(got), [[cx, cy], [cx, 479.5], [cx + f, cy]], atol=1e-9)
    # The horizon is TILT above the centre, f tan(TILT) = 108.6 px: rows above it have no ground point.
    assert np.isnan(gp.pixel_to_ground([[cx, cy - f * math.tan(TILT) - 1]])).all()
    assert np.isfinite(gp.pixel_to_ground([[cx, cy - f * math.tan(TILT) + 1]])).all()


def test_normalized_points_scale_with_the_camera():
    # dt-core's segments are in [0, 1]^2; the same normalised point is the same ground point at any size,
    # up to the half-pixel of the pixel-centre convention.
    big, small = gpj.GroundProjector(640, 480), gpj.GroundProjector(160, 120)
    np.testing.assert_allclose(big.normalized_to_ground([[0.5, 0.75]]), small.normalized_to_ground([[0.5, 0.75]]),
                               atol=2e-3)


def _gl_project(world, width, height):
    """gym-duckietown's _render_img camera for a robot at the origin heading +x, written out as OpenGL matrices:
    gluPerspective(fov, aspect) . glRotatef(tilt, 1, 0, 0) . glTranslatef(0, 0, 0.066) . gluLookAt(eye)."""
    eye = np.array([0.0, H_CAM, 0.0])
    fwd, up = np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    s = np.cross(fwd, up)
    u = np.cross(s, fwd)
    look = np.eye(4)
    look[:3, :3] = np.stack([s, u, -fwd])
    look[:3, 3] = -look[:3, :3] @ eye
    trans = np.eye(4)
    trans[2, 3] = FWD
    c, sn = math.cos(TILT), math.sin(TILT)
    rot = np.array([[1, 0, 0, 0], [0, c, -sn, 0], [0, sn, c, 0], [0, 0, 0, 1.0]])
    fy = 1 / math.tan(FOV / 2)
    near, far = 0.04, 100.0
    proj = np.array([[fy * height / width, 0, 0, 0], [0, fy, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])
    clip = proj @ rot @ trans @ look @ np.append(world, 1.0)
    ndc = clip[:3] / clip[3]
    return np.array([(ndc[0] + 1) / 2 * width - 0.5, (1 - ndc[1]) / 2 * height - 0.5])  # GL -> OpenCV pixels


@pytest.mark.parametrize("size", [(640, 480), (160, 120), (320, 240)])
def test_homography_matches_the_simulators_opengl_camera(size):
    gp = gpj.GroundProjector(*size)
    for x, y in [(0.2, 0.0), (0.3, 0.1), (0.25, -0.12), (0.6, 0.3)]:
        # robot frame (x forward, y left) -> world for heading +x: left is -z
        np.testing.assert_allclose(gp.ground_to_pixel([[x, y]])[0], _gl_project(np.array([x, 0.0, -y]), *size),
                                   atol=1e-6)


# ---- line detector ---------------------------------------------------------------------------------------
def hsv_rgb(h, s, v):
    return cv2.cvtColor(np.uint8([[[h, s, v]]]), cv2.COLOR_HSV2RGB)[0, 0]


def lines_image(width=160, height=120):
    """Grey road (V 60), a white band at columns 110..119 and a yellow band at 30..37, below row 40."""
    img = np.full((height, width, 3), 60, np.uint8)
    img[:, 110 * width // 160:120 * width // 160] = hsv_rgb(0, 10, 230)
    img[:, 30 * width // 160:38 * width // 160] = hsv_rgb(30, 200, 200)
    return img


def test_colour_ranges_are_dt_cores_and_the_hsv_baselines():
    from nav.closedloop.hsv_baseline import RANGES

    assert ld.COLORS["WHITE"] == [RANGES["dt-core"]["white-lane"]]
    assert ld.COLORS["YELLOW"] == [RANGES["dt-core"]["yellow-lane"]]
    assert ld.AGENT_COLORS["YELLOW"] == [((14, 100, 80), (35, 255, 255))]
    assert ld.DetectorConfig().img_size == (120, 160) and ld.DetectorConfig().top_cutoff == 40
    assert ld.DetectorConfig(img_height=480).img_size == (480, 640) and ld.DetectorConfig(480).top_cutoff == 160


def test_line_detector_finds_one_white_and_one_yellow_line():
    det = ld.LineDetector().detect(lines_image())
    white, yellow = det["WHITE"].lines * 160, det["YELLOW"].lines * 160  # x in detector pixels
    assert len(white) >= 2 and len(yellow) >= 2 and len(det["RED"].lines) == 0
    # Every segment is an edge of its band (Canny puts the edge within a pixel of the step) ...
    for lines, (lo, hi) in ((white, (110, 120)), (yellow, (30, 38))):
        xs = lines[:, [0, 2]]
        assert (np.minimum(abs(xs - lo), abs(xs - hi + 1)) <= 1.5).all()
        assert (lines[:, [1, 3]] / 160 * 120 >= 40 - 1e-9).all()  # and below the top cutoff (frame rows)
    # ... with its normal pointing off the paint: left edges point left (-x), right edges right.
    for d in (det["WHITE"], det["YELLOW"]):
        x = d.lines[:, 0] * 160
        left_edge = x < (x.min() + x.max()) / 2
        assert (d.normals[left_edge, 0] < -0.99).all() and (d.normals[~left_edge, 0] > 0.99).all()
        # End points ordered by the normal: the left edge runs up the image (p1 lower), the right edge down.
        dy = d.lines[:, 3] - d.lines[:, 1]
        assert (dy[left_edge] < 0).all() and (dy[~left_edge] > 0).all()


def test_normals_and_ordering_by_hand():
    mask = np.zeros((20, 20), np.uint8)
    mask[:, 10:] = 255  # paint right of column 10
    line = np.array([[10.0, 2.0, 10.0, 17.0]])  # down the image along the paint's left edge
    # n = ((y2 - y1) / L, (x1 - x2) / L) = (1, 0); 3 px behind (x 7) is clear, ahead (x 13) painted: flipped.
    np.testing.assert_allclose(ld.segment_normals(mask, line), [[-1.0, 0.0]])
    # direction (0, 15) x normal (-1, 0) = 0 * 0 - 15 * (-1) = 15 > 0: the ends are swapped.
    np.testing.assert_allclose(ld.order_by_normal(line, np.array([[-1.0, 0.0]])), [[10, 17, 10, 2]])


def test_detector_refuses_non_frames():
    with pytest.raises(TypeError, match="uint8"):
        ld.LineDetector().detect(np.zeros((120, 160, 3), np.float32))


# ---- lane filter -----------------------------------------------------------------------------------------
def lane_segments(d, phi, pieces=np.arange(0.12, 0.24, 0.03), length=0.02):
    """Ground segments of both edges of the white and yellow lines for a robot d left of the lane centre and
    turned phi left of it, end points ordered as the detector orders them (normal off the paint, on the
    segment's left on the ground: the outer white edge and the inner yellow edge run towards the robot)."""
    c = lf.FilterConfig()
    edges = [(WHITE, -c.lanewidth / 2, False), (WHITE, -c.lanewidth / 2 - c.linewidth_white, True),
             (YELLOW, c.lanewidth / 2, True), (YELLOW, c.lanewidth / 2 + c.linewidth_yellow, False)]

    def robot(s, l):  # lane frame (s along, l left of the centre) -> robot frame
        return [math.cos(phi) * s + math.sin(phi) * (l - d), -math.sin(phi) * s + math.cos(phi) * (l - d)]

    points, colors = [], []
    for color, l, receding in edges:
        for s in pieces:
            a, b = robot(s, l), robot(s + length, l)
            points.append([b, a] if receding else [a, b])
            colors.append(color)
    return np.array(points), np.array(colors)


@pytest.mark.parametrize("d, phi", [(0.06, 0.25), (-0.08, -0.35), (0.0, 0.05), (0.2, -0.15)])
def test_every_edge_votes_for_the_true_pose(d, phi):
    points, colors = lane_segments(d, phi)
    vd, vphi = lf.segment_votes(points, colors, lf.FilterConfig())
    np.testing.assert_allclose(vd, d, atol=1e-12)
    np.testing.assert_allclose(vphi, phi, atol=1e-12)


def test_lane_filter_recovers_the_pose_from_synthetic_segments():
    f = lf.LaneFilter()
    assert f.belief.shape == (23, 30)  # d -0.15..0.29 step 0.02, phi -1.5..1.4 step 0.1 (cells' lower edges)
    points, colors = lane_segments(0.06, 0.25)
    rng = np.random.default_rng(0)
    outliers = rng.uniform([0.1, -0.3], [0.3, 0.3], (6, 2, 2))  # a few random segments in range
    f.update(np.concatenate([points, outliers]), np.concatenate([colors, np.full(6, WHITE)]))
    # the centre of cell [0.05, 0.07) x [0.2, 0.3)
    np.testing.assert_allclose(f.estimate(), (0.06, 0.25), atol=1e-9)
    assert f.in_lane()


def test_segments_behind_far_or_red_do_not_vote():
    f = lf.LaneFilter()
    points, colors = lane_segments(0.06, 0.25)
    assert f.prepare(points, colors).all()
    far = points + [0.3, 0.0]  # midpoints beyond range_est 0.33 m
    behind = points.copy()
    behind[:, 0, 0] = -0.01
    assert not f.prepare(far, colors).any() and not f.prepare(behind, colors).any()
    assert not f.prepare(points, np.full(len(colors), ld.COLOR_ID["RED"])).any()
    before = f.belief.copy()
    f.update(far, colors)  # no vote: no update
    np.testing.assert_array_equal(f.belief, before)


def test_prediction_moves_the_belief_by_the_commanded_motion():
    f = lf.LaneFilter()
    f.belief = np.zeros_like(f.belief)
    f.belief[8, 20] = 1.0  # lower edges d 0.01, phi 0.5
    # d' = 0.01 + 0.2 * 0.5 * sin(0.5) = 0.0579 -> cell floor((0.0579 + 0.15) / 0.02) = 10;
    # phi' = 0.5 + 0.6 * 0.5 = 0.8 -> cell 23. Then the blur (1 x 2 cells) keeps the peak there.
    f.predict(0.5, 0.2, 0.6)
    assert np.unravel_index(f.belief.argmax(), f.belief.shape) == (10, 23)
    assert f.belief.sum() == pytest.approx(1.0)
    # The blur is a normalised Gaussian of sigma 1 cell in d: the neighbours hold exp(-1/2) of the peak.
    assert f.belief[11, 23] / f.belief[10, 23] == pytest.approx(math.exp(-0.5))
    # Zero motion leaves every cell in place (dt-core's float floor would move cell 1 to cell 0).
    for i in (1, 3, 20):
        f.belief = np.zeros_like(f.belief)
        f.belief[i, 7] = 1.0
        f.predict(1 / 30, 0.0, 0.0)
        assert np.unravel_index(f.belief.argmax(), f.belief.shape) == (i, 7)


def test_blur_is_scipys_gaussian_filter():
    ndimage = pytest.importorskip("scipy.ndimage")
    rng = np.random.default_rng(1)
    x = rng.random((23, 30))
    f = lf.LaneFilter()
    np.testing.assert_allclose(f._blur_d @ x @ f._blur_phi.T,
                               ndimage.gaussian_filter(x, (1.0, 2.0), mode="constant"), atol=1e-12)


def test_initial_belief_is_dt_cores_prior():
    f = lf.LaneFilter()
    # N(0, diag(0.1, 0.1)) at (d, phi) = (-0.01, 0.0): exp(-0.5 * 0.0001 / 0.1) / (2 pi 0.1)
    assert f.belief[7, 15] == pytest.approx(math.exp(-0.0005) / (2 * math.pi * 0.1))


# ---- lane controller -------------------------------------------------------------------------------------
def test_pid_steps_by_hand():
    pid = lc.LaneController()
    # first pose: no dt, nothing integrated: omega = -6 * 0.1 - 5 * 0.2 = -1.6
    assert pid.step(0.1, 0.2, None, wheels_moving=False) == pytest.approx((0.19, -1.6))
    # d_I = 0.1 * 0.1 = 0.01: omega = -0.6 - 1.0 - 0.3 * 0.01 = -1.603
    assert pid.step(0.1, 0.2, 0.1) == pytest.approx((0.19, -1.603))
    # errors clipped: d 0.3 -> d_thres 0.2615, phi 1.0 -> 0.75; d_I = 0.01 + 0.02615 = 0.03615:
    # omega = -6 * 0.2615 - 5 * 0.75 - 0.3 * 0.03615 = -5.329845
    assert pid.step(0.3, 1.0, 0.1)[1] == pytest.approx(-5.329845)
    assert pid.d_I == pytest.approx(0.03615)
    # |d_err| 0.005 < d_resolution 0.011 zeroes d_I; phi -0.6 -> theta_thres_min -0.5: -0.03 + 2.5 = 2.47
    assert pid.step(0.005, -0.6, 0.1)[1] == pytest.approx(2.47)
    assert pid.d_I == 0.0
    # d_I = 0.2 * 2 = 0.4 is clipped to its bound 0.3: omega = -1.2 - 0.5 - 0.3 * 0.3 = -1.79
    assert pid.step(0.2, 0.1, 2.0)[1] == pytest.approx(-1.79)
    assert pid.d_I == pytest.approx(0.3)
    # the sign of d_err changes: d_I reset; omega = -6 * (-0.05) - 5 * 0.1 = -0.2
    assert pid.step(-0.05, 0.1, 0.1)[1] == pytest.approx(-0.2)
    assert pid.d_I == 0.0
    # a stopped robot (last wheel command 0) resets the integrals
    pid.step(-0.05, 0.1, 0.1)
    assert pid.d_I == pytest.approx(-0.005)
    pid.step(-0.05, 0.1, 0.1, wheels_moving=False)
    assert pid.d_I == 0.0 and pid.phi_I == 0.0


def test_pid_defaults_are_dt_cores():
    c = lc.ControllerConfig()
    assert (c.v_bar, c.k_d, c.k_theta, c.k_Id, c.k_Iphi) == (0.19, -6.0, -5.0, -0.3, 0.0)
    assert (c.d_thres, c.theta_thres_min, c.theta_thres_max) == (0.2615, -0.5, 0.75)
    assert (c.d_resolution, c.phi_resolution, c.d_integral_bounds, c.phi_integral_bounds) == \
        (0.011, 0.051, (-0.3, 0.3), (-1.2, 1.2))
    a = lc.AGENT
    assert (a.v_bar, a.k_d, a.k_theta, a.k_Id, a.theta_thres_max) == (0.1, -10.0, -2.5, 0.0, 0.523)


# ---- the policy on a rendered synthetic road ---------------------------------------------------------------
def painted_road(d, phi, width=640, height=480):
    """A frame of the simulated camera over a straight lane, painted by projecting the lines' ground quads
    (white right, yellow left, dt-core's widths) through the homography: grey road, no texture."""
    gp = gpj.GroundProjector(width, height)
    c = lf.FilterConfig()
    img = np.full((height, width, 3), 60, np.uint8)

    def quad(l0, l1):  # lane-frame strip l0..l1 from 0.1 to 3 m ahead -> pixels
        corners = [(s, l) for s, l in ((0.08, l0), (3.0, l0), (3.0, l1), (0.08, l1))]
        xy = [[math.cos(phi) * s + math.sin(phi) * (l - d), -math.sin(phi) * s + math.cos(phi) * (l - d)]
              for s, l in corners]
        return np.round(gp.ground_to_pixel(xy) * 16).astype(np.int32)  # 4 bits of subpixel precision

    half = c.lanewidth / 2
    cv2.fillPoly(img, [quad(-half - c.linewidth_white, -half)], hsv_rgb(0, 10, 230).tolist(), cv2.LINE_8, 4)
    cv2.fillPoly(img, [quad(half, half + c.linewidth_yellow)], hsv_rgb(30, 200, 200).tolist(), cv2.LINE_8, 4)
    return img


@pytest.mark.parametrize("d, phi", [(0.0, 0.0), (0.06, 0.2), (-0.06, -0.2)])
def test_policy_estimates_the_pose_of_a_painted_road_and_steers_back(d, phi):
    pol = DtCorePolicy()
    v, omega, out = pol(painted_road(d, phi))
    assert v == pytest.approx(0.19) and out["votes"] >= 5  # the segments within range_est of the robot
    ml = pol.filter.measurement_likelihood(out["segments"], out["colors"])
    i, j = np.unravel_index(ml.argmax(), ml.shape)
    assert abs(-0.14 + 0.02 * i - d) <= 0.021 and abs(-1.45 + 0.1 * j - phi) <= 0.11
    if d or phi:
        assert np.sign(omega) == -np.sign(d)  # back towards the centre
    pol.reset()
    assert pol.last_command is None and pol.controller.d_I == 0.0


def test_policy_parameter_sets():
    default, agent = DtCorePolicy(), DtCorePolicy(params="agent")
    assert default.detector.colors == ld.COLORS and default.controller.config == lc.ControllerConfig()
    assert agent.detector.colors == ld.AGENT_COLORS and agent.controller.config == lc.AGENT
    assert DtCorePolicy(img_height=480).detector.config.img_size == (480, 640)


def test_policy_rejects_bad_settings():
    with pytest.raises(ValueError, match="params"):
        DtCorePolicy(params="nope")
    with pytest.raises(ValueError, match="img_height"):
        DtCorePolicy(img_height=8)


# ---- in the simulator --------------------------------------------------------------------------------------
@needs_sim
def test_lane_filter_measures_the_robots_offset_in_the_simulator(sim):
    """Frames of the outer lane's first straight tiles at the painted lane centre and 0.05 m to either side
    (votes of three poses 0.3 m apart, no motion in between): the estimate is the offset (d > 0 = left) to
    within a cell, heading straight. dt-core's lane centre (midway between the inner edges of the lines, lane
    0.23 m wide) is within a centimetre of the painted one here. Measured: d -0.04, 0.00, +0.04; phi -0.05."""
    from nav.closedloop import harness as ev

    track = ev.inf.Track.from_map(f"{ev.MAPS_DIR}/vitjax_loop.yaml")
    s0 = ev.first_straight(track)
    sim.reset(seed=0)
    for off in (-0.05, 0.0, 0.05):
        pol = DtCorePolicy()
        for ds in (0.0, 0.3, 0.6):
            x, z, a = track.lane_pose(s0 + ds, +1)
            frame, _ = sim.set_pose(x - off * math.sin(a), z - off * math.cos(a), a)  # off to the left
            pol.filter.update(*pol.segments(frame))
        d, phi = pol.filter.estimate()
        assert d == pytest.approx(off, abs=0.025) and abs(phi) <= 0.1


@needs_sim
def test_closed_loop_smoke(sim):
    """Ten simulated seconds from the start straight (300 frames at 160x120): finite commands every frame,
    one frame of hold, progress along the loop, no major infraction."""
    from nav.closedloop import harness as ev

    result = ev.evaluate(DtCorePolicy(), "lane", outer=1, inner=0, sim=sim, max_seconds=10.0, latency_frames=1)
    (run,) = result["runs"]
    assert run["steps"] == 300 and run["hold_frames"] == 1 and run["major"] == 0
    assert run["progress_m"] > 0.8  # 0.70 * 0.19 m/s for 10 s = 1.33 m at full speed
    assert run["laps"][0]["mean_abs_dist"] < 0.05


@needs_sim
def test_cli_runs_the_dt_core_baseline(tmp_path):
    out = tmp_path / "dtcore.json"
    r = subprocess.run([sys.executable, "-m", "nav.evaluate", "--baseline", "dt-core", "--scene", "lane",
                        "--laps", "1", "--sim-resolution", "160x120", "--max-seconds", "3", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "dt-core" in r.stdout and "120p" in r.stdout
    data = json.loads(out.read_text())
    assert data["model"] == "dt-core" and data["source"] == "dt-core" and data["resolution"] == 120
    assert data["command"].startswith("python -m nav.evaluate --baseline dt-core")
    (run,) = data["runs"]
    assert run["direction"] == "inner" and run["steps"] == 90
