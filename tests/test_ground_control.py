"""The ground controller form (vitjax/ground_control.py) and its camera model (vitjax/camera.py): ground
projection of known points, the lane model on drawn lines, the speed law, passing, one compile for a whole
drive, and a short simulator drive around a duckie with perfect perception (nav/closedloop/label_driver.py).

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_ground_control.py
"""
from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest

from nav.closedloop import harness, incidents, infractions as inf
from nav.closedloop.dtcore.ground_projection import GroundProjector
from nav.closedloop.label_driver import LabelPolicy, patch_classes
from sim import client as simclient
from vitjax import camera, controller, ground_control, nav
from vitjax.classes import CLASS_ID

G = 30  # a 240 input's class map
ASPECT = 4 / 3
GROUND = controller.ControllerConfig(task="obstacles", form="ground")
P = GROUND.ground
ROUND2 = dataclasses.replace(GROUND, ground=dataclasses.replace(P, swept=False, pass_near=0.0, pass_stopped=False,
                                                                turn_stopped=0.0))  # commit 84cf0bc
ROUND3 = dataclasses.replace(GROUND, ground=dataclasses.replace(P, pass_stopped=False, turn_stopped=0.0))  # 737c61d
_steer = jax.jit(controller.steer, static_argnums=(2, 3))


def test_principal_ray_meets_the_floor_where_trigonometry_says():
    """The image centre looks down the optical axis: forward + height / tan(tilt) ahead, on the centre line."""
    c = camera.SIM_CAMERA
    xy = camera.pixel_to_ground([[319.5, 239.5]], 640, 480)[0]
    expect = c["forward"] + c["height"] / math.tan(math.radians(c["tilt_deg"]))
    assert xy == pytest.approx([expect, 0.0], abs=1e-9)
    # a pixel above the horizon has no ground point; dt-core's projector is the same camera model
    assert np.isnan(camera.pixel_to_ground([[319.5, 0.0]], 640, 480)).all()
    back = GroundProjector(640, 480).ground_to_pixel([[0.3, 0.05], [0.5, -0.1]])
    assert camera.pixel_to_ground(back, 640, 480) == pytest.approx(np.array([[0.3, 0.05], [0.5, -0.1]]))


def test_patch_points_are_the_pixels_of_the_stretched_grid():
    """A (g, g) class map of a 4:3 frame: patch (i, j) is the camera pixel at its centre (or bottom edge)."""
    x, y = camera.patch_ground_points(G, G, ASPECT)
    w, h = G * 8 * ASPECT, G * 8
    i, j = 25, 7
    ref = camera.pixel_to_ground([[(j + 0.5) * w / G - 0.5, (i + 0.5) * h / G - 0.5]], w, h)[0]
    assert (x[i, j], y[i, j]) == pytest.approx(tuple(ref), rel=1e-6)
    bx, _ = camera.patch_ground_points(G, G, ASPECT, row_offset=1.0)
    assert bx[i, j] < x[i, j]  # the bottom edge is nearer
    c = camera.SIM_CAMERA  # the horizon: tilt above the optical axis, f = (h / 2) / tan(fov_y / 2) pixels
    horizon = h / 2 - (h / 2) / math.tan(math.radians(c["fov_y_deg"] / 2)) * math.tan(math.radians(c["tilt_deg"]))
    row = horizon / (h / G)  # 8.2 patch rows down
    assert np.isnan(x[: int(row)]).all() and np.isfinite(x[int(row) + 1:]).all()  # sky on top, floor below
    assert y[-1, 0] > 0 > y[-1, -1]  # y points left


def lane_map(yellow_y=0.1325, white_y=-0.1325, obstacles=()):
    """A class map whose patches lie on straight lines y = const on the ground, plus obstacle patches whose
    bottom edge is at the given (x, y) ground points."""
    x, y = camera.patch_ground_points(G, G, ASPECT)
    cm = np.zeros((G, G), np.int32)
    cm[np.isfinite(x) & (np.abs(y - yellow_y) < 0.02)] = CLASS_ID["yellow-lane"]
    cm[np.isfinite(x) & (np.abs(y - white_y) < 0.025)] = CLASS_ID["white-lane"]
    bx, by = camera.patch_ground_points(G, G, ASPECT, row_offset=1.0)
    for ox, oy in obstacles:
        d = np.where(np.isfinite(bx), np.hypot(bx - ox, (by - oy) * 3), np.inf)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        cm[max(0, i - 2): i + 1, max(0, j - 1): j + 2] = CLASS_ID["duck"]  # standing on (ox, oy)
    return cm


def drive(cm, frames=5, config=GROUND):
    phi = controller.initial_state(config)
    for _ in range(frames):
        phi, out = _steer(cm, phi, config, ASPECT)
    return phi, {k: np.asarray(v) for k, v in out.items()}


def test_centred_in_the_lane_it_drives_straight_at_full_speed():
    _, out = drive(lane_map())
    assert out["lane_model"][0] == pytest.approx(P.lane_width / 2, abs=0.01)  # yellow 13 cm left
    assert abs(float(out["omega"])) < 0.1 and float(out["v"]) == pytest.approx(GROUND.v, rel=0.01)
    assert not out["passing"] and float(out["obstacle_ahead_m"]) == 1e3


def test_off_centre_it_steers_back():
    """Robot 5 cm right of the centre (lines 5 cm further left): turn left; 5 cm left: turn right."""
    _, right = drive(lane_map(0.1825, -0.0825))
    _, left = drive(lane_map(0.0825, -0.1825))
    assert float(right["omega"]) > 0.3 and float(left["omega"]) < -0.3


@pytest.mark.parametrize("distance", [0.30, 0.40, 0.50])
def test_speed_law_slows_for_what_cannot_be_passed(distance):
    """An obstacle in our lane and one in the other lane beside it: no pass, v follows the speed law (the lane
    law's alone, the second round: the swept arc's dodge is tested below)."""
    cm = lane_map(obstacles=[(distance, 0.0), (distance + 0.05, 0.265)])
    _, out = drive(cm, config=ROUND2)
    seen = float(out["obstacle_ahead_m"])
    assert seen == pytest.approx(distance, abs=0.05)
    assert not out["passing"]
    nearest = min(seen, float(out["arc_clear_m"]))  # the lane's corridor or the arc driven, whichever is nearer
    assert nearest == pytest.approx(distance, abs=0.05)
    expect = GROUND.v * min(1.0, max(0.0, (nearest - P.stop) / (P.slow - P.stop)))
    expect /= 1 + P.curve_slow * abs(float(out["curvature"]))  # nearly straight: at most 1 % slower
    assert float(out["v"]) == pytest.approx(expect, rel=1e-5)
    assert 0 < float(out["v"]) < GROUND.v


def test_slower_in_a_tight_curve():
    """Lines bending right at 1 / 0.4 m: the commanded path bends right at least as hard, and v drops with it."""
    x, y = camera.patch_ground_points(G, G, ASPECT)
    cm = np.zeros((G, G), np.int32)
    bend = -(x ** 2) / (2 * 0.4)  # the lines' offset from a straight lane: a circle of radius 0.4 m, small-angle
    cm[np.isfinite(x) & (np.abs(y - (0.1325 + bend)) < 0.02)] = CLASS_ID["yellow-lane"]
    cm[np.isfinite(x) & (np.abs(y - (-0.1325 + bend)) < 0.025)] = CLASS_ID["white-lane"]
    _, out = drive(cm)
    curvature = float(out["curvature"])
    assert -4.5 < curvature < -2.0
    assert float(out["v"]) == pytest.approx(GROUND.v / (1 + P.curve_slow * abs(curvature)), rel=1e-5)
    assert float(out["omega"]) < 0


def test_stops_before_a_blocked_lane_and_does_not_spin():
    _, out = drive(lane_map(obstacles=[(0.2, 0.0), (0.25, 0.265)]), config=ROUND3)
    assert float(out["v"]) == 0.0 and float(out["omega"]) == 0.0


def test_a_stopped_robot_turns_in_place_towards_its_lane_with_turn_stopped_when_there_is_room():
    """Both lanes blocked 0.2 m ahead, the robot 5 cm right of its lane's centre: it stops; the third round stands
    still, the fourth turns in place left (towards the lane law's curvature) at turn_stopped, unless an object
    is nearer its axle than turn_clearance (the turning body would touch it)."""
    turning = dataclasses.replace(ROUND3, ground=dataclasses.replace(ROUND3.ground, turn_stopped=1.5))
    blocked = lane_map(0.1825, -0.0825, obstacles=[(0.2, 0.05), (0.25, 0.315)])
    _, still = drive(blocked, config=ROUND3)
    _, turns = drive(blocked, config=turning)
    assert float(still["v"]) == 0.0 and float(still["omega"]) == 0.0
    assert float(turns["v"]) == 0.0 and float(turns["omega"]) == 1.5
    _, near = drive(lane_map(0.1825, -0.0825, obstacles=[(0.14, 0.05), (0.25, 0.315)]), config=turning)
    assert float(near["v"]) == 0.0 and float(near["omega"]) == 0.0
    right = lane_map(0.0825, -0.1825, obstacles=[(0.2, -0.1), (0.2, 0.0), (0.25, 0.215)])  # 5 cm left of the centre
    _, turns_right = drive(right, config=turning)
    assert float(turns_right["v"]) == 0.0 and float(turns_right["omega"]) == -1.5


def test_fifth_round_candidates_stop_a_creeping_robot_and_let_it_turn_beside_what_is_ahead():
    """v_min: a speed-law v below it is 0 (off, the fourth round creeps on); turn_clearance_ahead: a point 0.13 m
    ahead leaves room for the front corners' 0.09 m circle, while the same point behind does not."""
    creep = lane_map(obstacles=[(0.225, 0.0), (0.25, 0.265)])  # just beyond the speed law's zero
    _, creeps = drive(creep, config=ROUND3)
    assert 0.0 < float(creeps["v"]) < 0.02
    fifth = dataclasses.replace(GROUND, ground=dataclasses.replace(P, v_min=0.02, turn_clearance_ahead=0.11))
    _, stops = drive(creep, config=fifth)
    assert float(stops["v"]) == 0.0
    near = lane_map(0.1825, -0.0825, obstacles=[(0.14, 0.05), (0.25, 0.315)])  # the turn test's near case
    phi, turns = drive(near, config=fifth)
    assert float(turns["v"]) == 0.0 and float(turns["omega"]) == P.turn_stopped
    # turn_hold: a robot already turning right where it stands goes on turning right, though the lane is left
    held = dataclasses.replace(fifth, ground=dataclasses.replace(fifth.ground, turn_hold=True))
    right = phi.at[5].set(-P.turn_stopped)
    _, flips = _steer(near, right, fifth, ASPECT)
    _, holds = _steer(near, right, held, ASPECT)
    assert float(flips["omega"]) == P.turn_stopped and float(holds["omega"]) == -P.turn_stopped


def test_an_object_on_the_arc_driven_is_dodged_on_the_road_side_that_is_free():
    """Our lane blocked 0.27 m ahead and the other lane 0.65 m ahead (no pass): the lane law alone drives
    straight on, slowing; the swept arc turns onto the nearest free arc, left (a right one would cross the white
    line), free as far as it looks."""
    cm = lane_map(obstacles=[(0.28, 0.0), (0.6, 0.265)])
    _, without = drive(cm, config=ROUND2)
    _, out = drive(cm, config=GROUND)
    assert abs(float(without["curvature"])) < 0.2 and not out["passing"]
    assert float(out["curvature"]) > 1.0 and float(out["arc_clear_m"]) >= P.swept_need
    # the arc is free but for the edge of the view: the speed law reads its clearance, no longer the lane's
    expect = GROUND.v * (float(out["arc_clear_m"]) - P.stop) / (P.slow - P.stop)
    assert float(out["v"]) == pytest.approx(expect / (1 + P.curve_slow * float(out["curvature"])), rel=1e-5)


def test_an_object_that_left_the_view_still_blocks_the_arc():
    """A duck at the bottom of the view, 3 cm right of our path: one frame later, driven 4 cm, it is nearer than
    the camera sees, but remembered (phi's obstacle points) and still on the arc, so the robot stops short."""
    phi, out = drive(lane_map(obstacles=[(0.16, -0.03)]), frames=1, config=GROUND)
    remembered = np.asarray(phi[7:]).reshape(2, -1)
    assert remembered[0].min() == pytest.approx(0.16, abs=0.03)
    phi = phi.at[4].set(0.04 / (P.speed_gain * P.period)).at[5].set(0.0)  # as if it drove 4 cm straight
    _, after = _steer(lane_map(), phi, GROUND, ASPECT)  # the duck is out of view
    assert float(after["arc_clear_m"]) < P.stop and float(after["v"]) == 0.0
    _, forgetful = _steer(lane_map(), controller.initial_state(GROUND), GROUND, ASPECT)
    assert float(forgetful["v"]) == pytest.approx(GROUND.v, rel=0.01)


def test_a_robot_standing_before_an_object_at_an_angle_passes_only_with_pass_stopped():
    """The lane 31 degrees off the heading (as at a curve's exit; no pass may start there, pass_near off) and a
    duck in our lane 0.3 m ahead: at rest, the fourth-round candidate starts the pass; moving, or without it, the
    robot stays in its lane."""
    x, y = camera.patch_ground_points(G, G, ASPECT)
    cm = np.zeros((G, G), np.int32)
    cm[np.isfinite(x) & (np.abs(y - (0.1325 + 0.6 * x)) < 0.02)] = CLASS_ID["yellow-lane"]
    cm[np.isfinite(x) & (np.abs(y - (-0.1325 + 0.6 * x)) < 0.025)] = CLASS_ID["white-lane"]
    waiting = dataclasses.replace(GROUND, ground=dataclasses.replace(ROUND3.ground, pass_near=0.0))
    stopping = dataclasses.replace(GROUND, ground=dataclasses.replace(ROUND3.ground, pass_near=0.0, pass_stopped=True))
    phi = controller.initial_state(waiting)
    for _ in range(10):  # the lane model finds the lines; the robot stands (the frame does not move)
        phi, _ = _steer(cm, phi.at[4].set(0.0).at[5].set(0.0), waiting, ASPECT)
    rest = phi.at[4].set(0.0).at[5].set(0.0)
    duck = lane_map(obstacles=[(0.3, 0.18)])
    cm[duck == CLASS_ID["duck"]] = CLASS_ID["duck"]
    _, waits = _steer(cm, rest, waiting, ASPECT)
    _, passes = _steer(cm, rest, stopping, ASPECT)
    _, moving = _steer(cm, rest.at[4].set(0.1), stopping, ASPECT)
    assert abs(float(waits["lane_model"][1])) > P.pass_max_slope  # no pass starts here
    assert float(waits["obstacle_ahead_m"]) < P.pass_trigger
    assert not bool(waits["passing"]) and bool(passes["passing"]) and not bool(moving["passing"])


def test_passes_on_the_left_when_the_other_lane_is_free():
    phi, out = drive(lane_map(obstacles=[(0.5, 0.0)]), frames=2)
    assert out["passing"] and float(out["omega"]) > 0.5  # towards the other lane
    # nothing in the lane it drives to: the full speed, slowed for the lane change's curvature only
    assert float(out["v"]) == pytest.approx(GROUND.v / (1 + P.curve_slow * abs(float(out["curvature"]))))
    assert float(phi[3]) == pytest.approx(float(out["obstacle_ahead_m"]) + P.pass_extra, abs=0.01)
    # out of view, the pass goes on for the distance left, then ends
    cm = lane_map()
    for _ in range(5):
        phi, out = _steer(cm, phi, GROUND, ASPECT)
    assert bool(out["passing"])
    left = float(phi[3])  # counted down by the commanded speed (slower while it steers)
    driven = 0.0
    while bool(out["passing"]) and driven < 2 * left:
        phi, out = _steer(cm, phi, GROUND, ASPECT)
        driven += P.speed_gain * float(out["v"]) * P.period
    assert not bool(out["passing"]) and driven == pytest.approx(left, abs=0.02)


def test_the_lane_model_moves_as_far_as_the_command_acted():
    """No line in view: the lane model is the previous one moved by the previous command over the time it acted
    (ground_control.with_elapsed): a command held 3 periods turns the lane 3 times as far, and a pass's distance
    left counts down 3 times as fast."""
    blank = np.zeros((G, G), np.int32)
    start = controller.initial_state(GROUND).at[3].set(1.0).at[4].set(GROUND.v).at[5].set(1.0)
    turned = {}
    for periods in (1, 3):
        phi = controller.with_elapsed(start, periods * P.period, GROUND)
        nxt, out = _steer(blank, phi, GROUND, ASPECT)
        turned[periods] = float(out["lane_model"][1])  # the lane's slope: minus the yaw turned
        driven = P.speed_gain * GROUND.v * periods * P.period
        assert float(nxt[3]) == pytest.approx(1.0 - driven, abs=1e-5)
        assert float(nxt[6]) == pytest.approx(P.period)  # the next frame: one period, unless told
    # the prior's pull towards (0 slope) is the same for both: the turn is what differs
    assert turned[1] < 0 and turned[3] == pytest.approx(3 * turned[1], rel=0.02)
    authors = controller.ControllerConfig(task="lane", form="integrating")
    assert float(controller.with_elapsed(controller.initial_state(authors), 0.1, authors)) == 0.0


def test_lane_following_reads_the_lines_only():
    """Task "lane": a duckie that the obstacles task passes, or one it stops for, changes nothing."""
    lane = controller.ControllerConfig(task="lane", form="ground")
    for obstacles in ([(0.45, 0.0)], [(0.2, 0.0), (0.25, 0.265)]):
        _, with_duck = drive(lane_map(obstacles=obstacles), frames=2, config=lane)
        _, without = drive(lane_map(), frames=2, config=lane)
        assert not with_duck["passing"] and float(with_duck["obstacle_ahead_m"]) == 1e3
        assert float(with_duck["v"]) == pytest.approx(float(without["v"]), rel=1e-3)


def test_lane_following_drives_as_the_second_round():
    """Task "lane" sees no objects: the default (fourth) round's commands equal the second round's exactly, in a
    straight, a tight curve and an offset (the lane rows of commit 84cf0bc stand for both)."""
    x, y = camera.patch_ground_points(G, G, ASPECT)
    curve = np.zeros((G, G), np.int32)
    bend = -(x ** 2) / (2 * 0.4)
    curve[np.isfinite(x) & (np.abs(y - (0.1325 + bend)) < 0.02)] = CLASS_ID["yellow-lane"]
    curve[np.isfinite(x) & (np.abs(y - (-0.1325 + bend)) < 0.025)] = CLASS_ID["white-lane"]
    third = controller.ControllerConfig(task="lane", form="ground")
    second = dataclasses.replace(third, ground=ROUND2.ground)
    for cm in (lane_map(obstacles=[(0.3, 0.0)]), curve, lane_map(0.1825, -0.0825)):
        phi3, out3 = drive(cm, frames=4, config=third)
        phi2, out2 = drive(cm, frames=4, config=second)
        assert (float(out3["v"]), float(out3["omega"])) == (float(out2["v"]), float(out2["omega"]))
        assert np.array_equal(np.asarray(phi3[:7]), np.asarray(phi2[:7]))


def test_hand_still_stops_the_ground_form():
    cm = lane_map()
    cm[-12:, :] = CLASS_ID["hand"]
    _, out = drive(cm, frames=1)
    assert float(out["v"]) == 0.0 and float(out["omega"]) == 0.0


def test_the_authors_forms_are_unchanged_by_the_third():
    """Same masks and numbers as before for proportional and integrating; phi stays a scalar for them."""
    cm = lane_map(0.1825, -0.0825)
    for form in ("proportional", "integrating"):
        cfg = controller.ControllerConfig(task="lane", form=form)
        phi = controller.initial_state(cfg)
        assert phi.shape == ()
        _, out = _steer(cm, phi, cfg, ASPECT)
        left, right = controller.navigation_masks(cm, cfg)
        assert float(out["left_energy"]) > 0 and np.asarray(out["left"]) == pytest.approx(np.asarray(left))


def test_one_compile_for_a_whole_drive():
    """nav.step with a ground-form pilot: one compiled variant for every frame of a drive, state a vector."""
    from vitjax import heads, segmenter, vit

    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("linear", 7))
    key = jax.random.key(0)
    params = {"backbone": vit.init(key, cfg.backbone), "head": heads.init(jax.random.fold_in(key, 1), cfg.head)}
    model = segmenter.Segmenter(params, cfg, tuple(range(7)), 64, {})
    pilot = nav.pilot(model, task="obstacles", resolution=64, form="ground")
    phi = nav.initial_state(pilot)
    assert phi.shape == (ground_control.STATE,)
    before = nav.compiled_cache_size()
    rng = np.random.default_rng(0)
    for _ in range(4):
        phi, out = nav.step(pilot, rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), phi)
    assert nav.compiled_cache_size() == before + 1
    assert phi.shape == (ground_control.STATE,) and np.isfinite(np.asarray(phi)).all()


def test_patch_classes_follow_the_training_targets_rule():
    from train.datasets.augment import targets

    labels = np.random.default_rng(1).integers(0, 7, (120, 160)).astype(np.uint8)
    assert (patch_classes(labels, 240) == targets(labels, 240)).all()


@pytest.mark.skipif(not simclient.available(), reason="simulator venv missing: run `bash sim/setup.sh`")
def test_short_drive_around_a_duckie_without_a_major():
    """Perfect perception on the training obstacle map: from 0.9 m before the duckie in the outer lane, 8 s of
    driving pass it (the axle 0.1 m beyond it) with no collision, no off-road."""
    name = "vitjax_obstacles"
    track = inf.Track.from_map(harness.map_path(name))
    with simclient.SimClient(name, 160, 120) as sim:
        sim.reset(seed=0)
        duck = next(o for o in sim.objects() if o["kind"] == "duckie" and track.road_coords(o["x"], o["z"])
                    is not None)
        s_duck = track.project(duck["x"], duck["z"])[0]
        frame, info = sim.set_pose(*track.lane_pose(s_duck - 0.9, +1))
        policy = LabelPolicy(sim, GROUND, resolution=160)
        major = inf.MajorDetector(contact_is_minor=True)
        progress = inf.Progress(track, +1, track.project(*info["pos"])[0])
        passed = False
        for k in range(8 * 30):
            v, omega, out = policy(frame)
            passed |= bool(out["passing"])
            frame, info = sim.step(v, omega)
            progress.update(track.project(*info["pos"])[0])
            reason = major.update(k / 30, info, progress.value)
            assert reason in (None, "contact"), (reason, k, info["pos"])
        assert passed and progress.value > 1.0  # it went past the duckie, not stopped before it
        # the incident recorder's truth is this driver's class map on the same view: perfect perception is
        # never charged to perception
        recorder = incidents.Recorder(30.0, sim)
        _, _, out = policy(frame)
        recorder.command(out, (0.0, 0.0), 1)
        recorder.frame(8.0, frame, info)
        assert (recorder.ring[-1].truth == out["class_map"]).all()


def test_the_whole_body_check_dodges_as_the_arc_check_does():
    """swept_body (off by default): the dodge of the test above still turns left onto a free arc."""
    whole = dataclasses.replace(GROUND, ground=dataclasses.replace(P, swept_body=True))
    cm = lane_map(obstacles=[(0.28, 0.0), (0.6, 0.265)])
    _, out = drive(cm, config=whole)
    assert float(out["curvature"]) > 1.0 and float(out["arc_clear_m"]) >= P.swept_need
    assert not P.swept_body
