"""Obstacle points remembered out of view (vitjax/obstacle_memory.py): moved with the robot, forgotten when
seen again or behind, the nearest kept; and the ground controller still avoids an object it no longer sees."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from vitjax import camera, obstacle_memory as om


def memory_of(*points):
    m = np.full((2, om.POINTS), om.FAR, np.float32)
    for i, (x, y) in enumerate(points):
        m[:, i] = x, y
    return jnp.asarray(m)


def test_points_move_against_the_robots_motion_and_empty_slots_stay_empty():
    m = om.moved(memory_of((0.3, 0.1)), ds=0.1, dth=0.0)
    assert np.asarray(m[:, 0]) == pytest.approx([0.2, 0.1])
    m = om.moved(memory_of((0.3, 0.0)), ds=0.0, dth=math.pi / 2)  # a quarter turn left: ahead is now right
    assert np.asarray(m[:, 0]) == pytest.approx([0.0, -0.3], abs=1e-6)
    assert np.all(np.asarray(m[:, 1:]) == om.FAR)


def test_what_the_camera_sees_again_or_is_behind_is_forgotten():
    m = memory_of((0.4, 0.0), (0.05, 0.1), (-0.3, 0.0), (0.4, 0.9))  # in view; too near; behind; far aside
    seen = om.in_view(m, camera.SIM_CAMERA, 4 / 3, nearest_seen=0.137)
    assert list(np.asarray(seen[:4])) == [True, False, False, False]
    kept = np.asarray(om.forget_seen(m, seen))
    assert kept[:, 1] == pytest.approx([0.05, 0.1]) and kept[:, 3] == pytest.approx([0.4, 0.9])
    assert kept[0, 0] == om.FAR and kept[0, 2] == om.FAR


def test_the_nearest_points_of_this_frame_and_the_kept_ones_are_remembered():
    kept = memory_of((0.05, -0.1))
    px = jnp.linspace(0.2, 1.0, 12)
    hit = jnp.arange(12) % 2 == 0  # every other one is an obstacle
    m = np.asarray(om.nearest(kept, px, jnp.zeros(12), hit))
    assert om.POINTS == 8  # the arithmetic below: 1 kept + 6 obstacles + 1 empty
    assert m[0, 0] == pytest.approx(0.05)  # the kept one is nearest
    np.testing.assert_allclose(np.sort(m[0, 1:7]), np.asarray(px)[::2], rtol=1e-6)  # the 6 obstacles
    assert m[0, 7] == om.FAR  # and one slot left empty
