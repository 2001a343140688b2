"""The swept arc: distances along circles of known radius, and the choice of the free arc nearest the wanted one."""
import jax.numpy as jnp
import numpy as np
import pytest

from vitjax import camera, swept_path


def on_circle(curvature, arc_length, lateral=0.0):
    """The ground point `arc_length` along the arc of `curvature` from the axle, `lateral` m outside it."""
    r = 1.0 / curvature
    theta = arc_length * curvature
    return np.sin(theta) * (r - lateral), r - np.cos(theta) * (r - lateral)


@pytest.mark.parametrize("curvature", [4.0, -2.5, 1e-6])
def test_a_point_on_the_arc_is_as_far_as_the_arc_length(curvature):
    x, y = on_circle(curvature, 0.3, lateral=0.05)
    reach = swept_path.arc_clearance(jnp.array([x]), jnp.array([y]), jnp.array([True]), jnp.array([curvature]),
                                     half_width=0.08, horizon=0.6)
    assert float(reach[0]) == pytest.approx(0.3, abs=1e-4)


def test_points_beside_the_arc_behind_the_robot_or_not_obstacles_do_not_count():
    x, y = on_circle(4.0, 0.3, lateral=0.12)  # outside the half width
    px = jnp.array([x, -0.2, 0.25])
    py = jnp.array([y, 0.0, 0.0])
    hit = jnp.array([True, True, False])  # behind the axle; on the straight arc but not an obstacle
    reach = swept_path.arc_clearance(px, py, hit, jnp.array([4.0, 0.0]), half_width=0.1, horizon=0.6)
    np.testing.assert_allclose(np.asarray(reach), [0.6, 0.6])


def test_the_wanted_arc_is_kept_when_free_else_the_nearest_free_one():
    candidates = jnp.array([0.5, -4.0, -2.0, 0.0, 2.0, 4.0])  # [0] is the wanted curvature
    k, d = swept_path.choose_arc(0.5, candidates, jnp.array([0.4, 0.6, 0.6, 0.6, 0.6, 0.6]), need=0.3)
    assert (float(k), float(d)) == (0.5, pytest.approx(0.4))
    k, d = swept_path.choose_arc(0.5, candidates, jnp.array([0.2, 0.6, 0.1, 0.1, 0.5, 0.6]), need=0.3)
    assert (float(k), float(d)) == (2.0, 0.5)
    k, d = swept_path.choose_arc(0.5, candidates, jnp.array([0.2, 0.25, 0.1, 0.1, 0.1, 0.05]), need=0.3)
    assert (float(k), float(d)) == (-4.0, 0.25)  # nothing free: the arc that goes furthest


@pytest.mark.parametrize("curvature", [3.0, -5.0, 8.0])
def test_an_arc_is_in_view_until_the_camera_frame_says_it_leaves(curvature):
    """The point where arc_in_view says the arc leaves the view projects inside the 320x240 frame (by the
    camera's homography), and a point a little further along it projects outside its width."""
    reach = float(swept_path.arc_in_view(jnp.array([curvature, 0.0]), camera.SIM_CAMERA, 4 / 3, near=0.12,
                                         horizon=0.6, samples=240)[0])
    assert 0.12 < reach < 0.6
    h = camera.ground_to_pixel_homography(320, 240)
    for s, inside in ((reach, True), (reach + 0.01, False)):
        x, y = on_circle(curvature, s)
        u, _, w = h @ np.array([x, y, 1.0])
        assert (-0.5 <= u / w <= 319.5) == inside  # pixel centres: the frame spans -0.5 .. 319.5


def test_a_straight_arc_stays_in_view():
    reach = swept_path.arc_in_view(jnp.array([0.0, 1e-6]), camera.SIM_CAMERA, 4 / 3, near=0.12, horizon=0.6)
    np.testing.assert_allclose(np.asarray(reach), [0.6, 0.6])


def body(px, py, curvatures, hit=None, **kw):
    hit = jnp.ones(len(px), bool) if hit is None else jnp.asarray(hit)
    args = dict(front=0.09, rear=0.13, half_width=0.08, horizon=0.6) | kw
    return np.asarray(swept_path.body_clearance(jnp.asarray(px), jnp.asarray(py), hit, jnp.asarray(curvatures),
                                                **args))


def test_the_body_stops_short_of_a_point_ahead_by_its_front():
    # straight at a point 0.4 m ahead: the front (0.09 m) meets it after 0.31 m; poses every 0.6 / 32 m
    assert body([0.4], [0.0], [0.0]) == pytest.approx([0.6 * 16 / 32])
    assert body([0.4], [0.2], [0.0]) == pytest.approx([0.6])  # beside the path: never covered
    assert body([0.4], [0.2], [8.0]) == pytest.approx([32 * 0.08 / 8.0])  # clear as far as 0.08 rad steps go


def test_a_hard_turn_swings_the_rear_into_a_point_the_arc_check_misses():
    """Turning left at radius 0.125 m swings the rear-right corner (0.26 m from the turn's centre) out over a
    point 0.24 m from it, just right of and behind the axle, after 5-18 degrees of turn (0.012-0.039 m of arc);
    driving straight never covers it. arc_clearance sees nothing on either arc (the point is behind the axle)."""
    px, py = [0.24 * np.cos(np.radians(255))], [0.125 + 0.24 * np.sin(np.radians(255))]  # (-0.062, -0.107)
    reach = body(px, py, [8.0, 0.0], half_width=0.1)
    assert reach[0] < 0.039 and reach[1] == pytest.approx(0.6)
    arc = swept_path.arc_clearance(jnp.asarray(px), jnp.asarray(py), jnp.array([True]), jnp.array([8.0, 0.0]),
                                   half_width=0.1, horizon=0.6)
    np.testing.assert_allclose(np.asarray(arc), [0.6, 0.6])


def test_points_under_the_body_now_and_non_obstacles_do_not_block():
    assert body([0.0, 0.3], [0.0, 0.0], [0.0], hit=[True, False]) == pytest.approx([0.6])
    assert body([0.3, 0.31], [0.0, 0.0], [0.0], min_hits=3) == pytest.approx([0.6])  # two hits: not a wall
