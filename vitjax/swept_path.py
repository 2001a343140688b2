"""How far the robot can drive along an arc before its body meets a point on the ground, and the arc nearest a
wanted one that is free.

    reach = arc_clearance(px, py, hit, curvatures, half_width=0.1, horizon=0.6)   # (K,) m
    reach = body_clearance(px, py, hit, curvatures, front=0.09, rear=0.13, half_width=0.1, horizon=0.6)
    reach = jnp.minimum(reach, arc_in_view(curvatures, camera, aspect, near=0.12, horizon=0.6))
    k, d = choose_arc(k_wanted, candidates, reach, need=0.3)

Why (vitjax/ground_control.py's speed law and passes look for objects in a lane's corridor, with the lane read
over a short band and extrapolated past it): at a curve's exit the robot can swing wide, or meet an object just
beyond the exit, where no lane corridor covers the path it is really on. The path it is on is the arc of the
curvature it commands, so the objects on that arc are the ones it will hit.

An arc from the axle (x forward, y left) with curvature k (1/m, left +) is the circle through the origin tangent
to x, centre (0, 1/k). With u = k (x^2 + y^2) - 2 y, a point's distance to that circle is |u| / (1 + sqrt(1 + k u))
and its place along the arc atan2(k x, 1 - k y) / k; both are smooth through k = 0 (the straight line: |y| and x).
"""
from __future__ import annotations

import math

import jax.numpy as jnp


def arc_clearance(px, py, hit, curvatures, half_width: float, horizon: float, min_hits: int = 1):
    """(K,) m: for each curvature, the arc length to the `min_hits`-th `hit` point within `half_width` of the arc
    (the robot's half width with a margin), `horizon` where there are fewer nearer. px, py, hit: (n,) ground
    points (m) and which of them are obstacles; curvatures: (K,) 1/m. min_hits 2: a lone stray patch of a
    segmenter is not a wall, while a real object's bottom edge spans several patch columns."""
    k = curvatures[:, None]  # (K, 1)
    x, y = px[None, :], py[None, :]  # (1, n)
    u = k * (x * x + y * y) - 2.0 * y  # (K, n)
    lateral = jnp.abs(u) / (1.0 + jnp.sqrt(jnp.maximum(1.0 + k * u, 0.0)))
    small = jnp.abs(k) < 1e-4
    along = jnp.where(small, x, jnp.arctan2(k * x, 1.0 - k * y) / jnp.where(small, 1.0, k))  # (K, n) m
    on = hit[None, :] & (lateral < half_width) & (along > 0)
    along = jnp.where(on, along, horizon)
    nearest = jnp.min(along, axis=-1) if min_hits == 1 else jnp.sort(along, axis=-1)[:, min_hits - 1]
    return nearest.clip(max=horizon)


def body_clearance(px, py, hit, curvatures, front: float, rear: float, half_width: float, horizon: float,
                   samples: int = 32, max_turn: float = 0.08, min_hits: int = 1):
    """(K,) m: for each curvature, how far the axle can drive along its arc before the whole body, the rectangle
    from `rear` m behind the axle to `front` m ahead of it and `half_width` either side, covers `min_hits` hit
    points at one of `samples` poses along it, spaced horizon / samples apart and at most `max_turn` rad of heading
    (the last free pose's arc length; where none is blocked, as far as the poses go, `horizon` for all but the
    tightest arcs). Unlike `arc_clearance`, which asks only about points ahead along the arc, this counts the rear
    corners' swing in a hard turn, which sweeps ground beside and behind the axle. Points the body covers where
    it stands now are left out: it cannot steer away from what it already touches. px, py, hit: (n,)."""
    k = curvatures[:, None]  # (K, 1)
    step = jnp.minimum(horizon / samples, max_turn / jnp.maximum(jnp.abs(k), 1e-6))  # (K, 1) m between poses
    s = step * jnp.arange(1, samples + 1)  # (K, S) m
    small = jnp.abs(k) < 1e-4
    safe = jnp.where(small, 1.0, k)
    x0 = jnp.where(small, s, jnp.sin(k * s) / safe)[..., None]  # (K, S, 1) the axle's pose along the arc
    y0 = jnp.where(small, 0.0, (1.0 - jnp.cos(k * s)) / safe)[..., None]
    c, sn = jnp.cos(k * s)[..., None], jnp.sin(k * s)[..., None]
    dx, dy = px - x0, py - y0  # (K, S, n)
    bx, by = c * dx + sn * dy, c * dy - sn * dx  # in the body's frame at that pose

    def covers(bx, by):
        return (bx <= front) & (bx >= -rear) & (jnp.abs(by) <= half_width)

    counted = hit & ~covers(px, py)  # (n,)
    blocked = jnp.sum(counted & covers(bx, by), axis=-1) >= min_hits  # (K, S)
    first = jnp.argmax(blocked, axis=-1)  # (K,)
    last_free = jnp.take_along_axis(s, jnp.maximum(first - 1, 0)[:, None], axis=-1)[:, 0]
    return jnp.where(jnp.any(blocked, axis=-1), jnp.where(first == 0, 0.0, last_free), s[:, -1]).clip(max=horizon)


def arc_in_view(curvatures, camera: dict, aspect: float, near: float, horizon: float, samples: int = 16):
    """(K,) m: how far each arc runs, from `near` on (the ground nearer was seen in earlier frames), before it
    leaves the camera's horizontal field of view (`horizon` if it stays in): beyond, the ground is unseen and an
    arc through it is not known to be free. camera: vitjax/camera.py's height, tilt_deg, fov_y_deg, forward;
    aspect: frame width / height. A ground point (x, y) is in the frame's width when |y| <= tan(half the
    horizontal field of view) times its depth along the optical axis, (x - forward) cos(tilt) + height sin(tilt)."""
    tilt = math.radians(camera["tilt_deg"])
    tan_half = aspect * math.tan(math.radians(camera["fov_y_deg"]) / 2)
    s = near + (horizon - near) * jnp.arange(1, samples + 1) / samples  # (S,) m along the arc
    k = curvatures[:, None]  # (K, 1)
    small = jnp.abs(k) < 1e-4
    safe = jnp.where(small, 1.0, k)
    x = jnp.where(small, s, jnp.sin(k * s) / safe)  # (K, S)
    y = jnp.where(small, 0.0, (1.0 - jnp.cos(k * s)) / safe)
    depth = (x - camera["forward"]) * math.cos(tilt) + camera["height"] * math.sin(tilt)
    seen = (depth > 0) & (jnp.abs(y) <= tan_half * depth)
    first_out = jnp.argmin(seen, axis=-1)  # (K,) the first unseen sample (0 when all are seen)
    before = jnp.where(first_out == 0, near, s[jnp.maximum(first_out - 1, 0)])
    return jnp.where(jnp.all(seen, axis=-1), horizon, before)


def choose_arc(k_wanted, candidates, reach, need: float):
    """(curvature, its clearance): the wanted curvature (reach[0], candidates[0] = k_wanted) when it is free for
    `need` m; else the free candidate nearest to it; when none is free, the one that goes furthest."""
    free = reach >= need
    nearest_free = jnp.argmin(jnp.where(free, jnp.abs(candidates - k_wanted), jnp.inf))
    pick = jnp.where(free[0], 0, jnp.where(jnp.any(free), nearest_free, jnp.argmax(reach)))
    return candidates[pick], reach[pick]
