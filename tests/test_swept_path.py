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
