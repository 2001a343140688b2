"""Obstacle points remembered while they are out of the camera's view, carried from frame to frame in phi.

    memory = moved(memory, ds, dth)                        # (2, POINTS) x, y in the robot's frame now
    kept = forget_seen(memory, in_view(memory, ...))       # what the new frame sees, it sees again itself
    memory = nearest(kept, px, py, hit)                    # this frame's nearest points and the kept ones

Why: a robot passing an object close by loses it from view (the camera looks ahead, about 45 degrees either
side, and not nearer than about 0.14 m), and the lane law then turns back into the lane, into the object's
side. Its bottom-edge points, moved by the commanded motion, stay obstacles for the swept arc
(vitjax/swept_path.py) until they come back into view, fall behind the robot or are displaced by nearer ones.
An empty slot is a point FAR away.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

POINTS = 8  # remembered obstacle points (phi holds their x and y)
FAR = 1e3  # m: an empty slot
BEHIND = -0.2  # m: a point this far behind the axle can no longer be hit


def empty():
    """(2, POINTS) float32: no point remembered."""
    return jnp.full((2, POINTS), FAR, jnp.float32)


def moved(memory, ds, dth):
    """(2, POINTS): the points in the robot's frame after it drove ds m and turned dth rad (left +)."""
    x, y = memory[0] - ds, memory[1]
    c, s = jnp.cos(dth), jnp.sin(dth)
    keep = memory[0] < FAR / 2
    return jnp.where(keep, jnp.stack([c * x + s * y, -s * x + c * y]), FAR)


def in_view(memory, camera: dict, aspect: float, nearest_seen: float):
    """(POINTS,) bool: the points the camera sees now (ahead of `nearest_seen` m and inside the frame's width;
    the same camera model as vitjax/swept_path.arc_in_view)."""
    x, y = memory[0], memory[1]
    tilt = math.radians(camera["tilt_deg"])
    tan_half = aspect * math.tan(math.radians(camera["fov_y_deg"]) / 2)
    depth = (x - camera["forward"]) * math.cos(tilt) + camera["height"] * math.sin(tilt)
    return (x >= nearest_seen) & (jnp.abs(y) <= tan_half * depth)


def forget_seen(memory, seen):
    """(2, POINTS): the points not seen now and not behind the robot (the others become empty)."""
    gone = seen | (memory[0] < BEHIND)
    return jnp.where(gone[None, :], FAR, memory)


def nearest(kept, px, py, hit):
    """(2, POINTS): the POINTS nearest the axle of this frame's obstacle points (px, py, hit: (n,)) and the
    kept ones."""
    x = jnp.concatenate([jnp.where(hit, px, FAR), kept[0]])
    y = jnp.concatenate([jnp.where(hit, py, 0.0), kept[1]])
    _, order = jax.lax.top_k(-jnp.hypot(x, y), POINTS)
    empty_slot = x[order] >= FAR / 2
    return jnp.stack([jnp.where(empty_slot, FAR, x[order]), jnp.where(empty_slot, FAR, y[order])])
