"""The "ground" controller form: the class map projected onto the floor, a lane model fitted to the lines, a
tracking law on that lane, a speed law for what is ahead, and passing in the other lane when it is free.

    cfg = ControllerConfig(task="obstacles", form="ground")     # vitjax/controller.py selects this form
    phi = initial_state(cfg.ground)                               # (STATE,) float32
    phi, out = step(class_map, phi, cfg.ground, v_max=cfg.v, omega_max=cfg.omega_max, aspect=4 / 3)

Why a third form (the authors' two are kept as they are): their steering is a difference of image-half energies,
so an obstacle straight ahead puts equal energy in both halves and the command cancels; nothing slows down; and
the robot has no notion of which lane it is in. Here, per frame (all shapes static, one compiled call):

1. Every patch of the (g, g) class map is put on the ground (vitjax/camera.py: the camera's height, tilt and
   field of view, the frame's aspect ratio; trace-time constants), x forward and y left of the wheel axle.
2. Lane model: the yellow line is y = a + b x + c x^2 over the band `near` <= x <= `far`. Yellow patches lie
   on it; a white patch is our lane's right line, one lane width (measured across the lane, so more along y
   where the lane runs at an angle) to its right, unless it lies over half a lane width left of it (then it
   is the other lane's outer line). One weighted least-squares fit of all of them, robust (a second pass
   down-weights patches far off the first), pulled towards the previous frame's model moved by the previous
   command (`prior` patches' worth, its x^2 term fading by `curvature_fade`): the filter across frames, which
   also carries the model through frames with no line in view.
3. Obstacles (task "obstacles" only; lane following reads the lines only, as the authors' lane masks do, so
   that a yellow dash the segmenter calls a duck neither stops the robot nor starts a pass): the bottom patch
   of each column of a duckie or duckiebot is where it stands. The nearest one within
   `corridor` of our lane's centre is `ahead`, of the other lane's `other` (beyond the band the lane is taken
   to go on straight). Signs stand beside the road: they are never passed, they only slow the robot.
4. Passing: when `ahead` is nearer than `pass_trigger`, the other lane is free `pass_clear` beyond it and the
   lane is straight where it is read (a pass is not started into a curve, where the lanes ahead are
   extrapolated, unless the object is nearer than `pass_near`, inside the band where the lane is read, or the
   robot stands still before it with `pass_stopped`: else it would wait there for ever), the
   target becomes the other lane until the robot has driven `pass_extra` past the object (the distance left is
   state, counted down by the commanded speed). A pass into something nearer than what it passes is called off.
5. Swept arc (`swept`, vitjax/swept_path.py): the lane corridors miss what stands on the path the robot is
   really on when it swings wide at a curve's exit or meets an object just past it. The arc of the curvature
   the steering law below wants is checked for obstacle points (`min_hits` within `half_width`): this frame's
   bottom edges and those remembered since they left the view (vitjax/obstacle_memory.py: an object passed
   close by is still there when the lane law turns back). When it is blocked nearer than `swept_need`, the
   nearest of `swept_candidates` arcs that is free is steered instead; the white lines are walls for those (a
   dodge stays on the road), and so is the edge of the view (beyond it nothing is known to be free). Its
   clearance is d below: with the lane's nearest object when the lane law's arc is free, alone on a dodge.
6. Speed law: v = v_max * clip((d - stop) / (slow - stop), 0, 1) / (1 + curve_slow |curvature|) for the nearest
   object d in the lane being driven or on the arc, and the path curvature steered: it slows for what is near,
   stops for what cannot be passed, and slows in tight curves. Stopped, it turns in place towards the lane law's
   curvature (`turn_stopped`) when no obstacle point is within `turn_clearance` of the axle: a robot that stopped
   facing the road's edge, its object out of view and remembered only, turns until it sees the object again,
   and `pass_stopped` (step 4) then starts the pass.
7. Steering, law "tracking" (the default; nav/closedloop/privileged.py's law on the true pose, Kanayama et al.):
   yaw rate = u (kappa + k_y e + k_h sin(heading error)) with e the target lane centre's offset at the axle
   (clipped to `max_offset`, so a lane change runs at a bounded angle), kappa the model's curvature `preview`
   ahead and u the ground speed; law "pursuit": pure pursuit of the centre `lookahead` ahead. omega = yaw rate /
   yaw_gain (DuckietownEnv's command-to-motion gains, measured in the simulator).

The parameters were tuned on the training maps with perfect perception (nav.evaluate --baseline labels) and
frozen before any held-out map or random layout was driven; every results JSON records them.
phi (STATE,) float32 = [a, b, c, pass_left_m, v_prev, omega_prev, elapsed_s, x (POINTS,), y (POINTS,)], the last
two the obstacle points remembered out of view (vitjax/obstacle_memory.py); elapsed_s is the time from the
previous frame to this one, driven under the previous command: `period` unless the caller says otherwise
(`with_elapsed`: a loop whose model takes longer than a period holds each command several periods, and the lane
model must move that far).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from vitjax import camera, obstacle_memory, swept_path
from vitjax.classes import CLASS_ID

# gym-duckietown 6.1.34, measured: ground speed = SPEED_GAIN * v m/s, yaw rate = YAW_GAIN * omega rad/s (DuckietownEnv's
# [v, omega] -> wheel duty -> duckietown_world's DB18 model); nav/closedloop/privileged.py uses the same numbers.
SIM_SPEED_GAIN = 0.699
SIM_YAW_GAIN = 0.4455
ROAD_OBSTACLES = ("duckiebot", "duck")  # passed in the other lane; a "sign" only slows the robot
STATE = 7 + 2 * obstacle_memory.POINTS  # a, b, c, pass_left_m, v_prev, omega_prev, elapsed_s, remembered x, y


@dataclasses.dataclass(frozen=True)
class GroundParams:
    """The ground form's parameters (metres, seconds); frozen, recorded with every results JSON."""

    camera_height: float = camera.SIM_CAMERA["height"]
    camera_tilt_deg: float = camera.SIM_CAMERA["tilt_deg"]
    camera_fov_y_deg: float = camera.SIM_CAMERA["fov_y_deg"]
    camera_forward: float = camera.SIM_CAMERA["forward"]
    speed_gain: float = SIM_SPEED_GAIN
    yaw_gain: float = SIM_YAW_GAIN
    lane_width: float = 0.265  # yellow middle to white middle (0.444-0.476 tile of 0.585 m)
    near: float = 0.12  # m ahead of the axle: the band where the lines are read
    far: float = 0.32
    prior: float = 1.0  # weight of the previous frame's lane model, in patches
    robust: float = 0.1  # m: residual scale of the second, down-weighting pass
    curvature_fade: float = 0.9  # per period, of the previous model's x^2 term in the prior
    law: str = "tracking"  # "pursuit" (of the centre `lookahead` ahead) or "tracking" (Kanayama's, k_y, k_h)
    lookahead: float = 0.22  # m: pure pursuit's target distance
    k_y: float = 60.0  # 1/m^2: tracking, lateral gain (nav/closedloop/privileged.py's)
    k_h: float = 15.0  # 1/m: tracking, heading gain
    preview: float = 0.1  # m: tracking, where the lane's curvature is read
    max_offset: float = 0.1  # m: tracking, the lateral error it acts on at most (changes lanes at asin(k_y x / k_h))
    corridor: float = 0.12  # m either side of a lane centre that counts as in that lane
    stop: float = 0.22  # m: the speed law's zero
    slow: float = 0.55  # m: full speed beyond
    pass_trigger: float = 0.75  # m: change lanes when an object in ours is nearer
    pass_clear: float = 0.6  # m: the other lane must be free this far beyond the object
    pass_extra: float = 0.45  # m: stay in the other lane this far past the object's near edge
    pass_max_slope: float = 0.35  # start a pass only with the lane within atan(0.35) = 19 degrees of the heading
    pass_max_curvature: float = 0.3  # 1/m: ... and the lane straight (radius over 3 m) where it is read,
    pass_near: float = 0.35  # m: ... or the object this near, inside the band where the lane is read (0: never)
    curve_slow: float = 0.1  # m: v is divided by 1 + curve_slow * |the commanded path curvature (1/m)|
    # Round three (pass_near above and the swept arc), frozen 2026-12-24 before its held-out rows were driven;
    # GroundParams(swept=False, pass_near=0.0) drives exactly as the second round (commit 84cf0bc's rows).
    swept: bool = True  # check the commanded arc itself for objects (vitjax/swept_path.py), and dodge on it
    half_width: float = 0.1  # m: the robot's half width with a margin, for the swept arc
    line_margin: float = 0.03  # m: a dodge may not take the robot's centre this near a white line (off the road)
    min_hits: int = 2  # obstacle patches on an arc that block it
    swept_need: float = 0.3  # m: an arc free this far is taken as it is; else the nearest free one
    swept_horizon: float = 0.6  # m: how far along an arc objects count
    swept_max_curvature: float = 8.0  # 1/m: the candidates span +-this ...
    swept_candidates: int = 33  # ... in this many curvatures
    # Round four (the third round's held-out "stuck" majors: a robot stopped for ever before an object in a curve,
    # or facing the road's edge after a dodge with the object out of view, remembered only), frozen 2026-12-24
    # before its held-out rows were driven; pass_stopped=False, turn_stopped=0.0 drive exactly as the third round.
    pass_stopped: bool = True  # a robot stopped before what stands in its lane starts the pass, curve or not
    turn_stopped: float = 1.5  # omega: a stopped robot turns in place this fast towards the lane law's curvature,
    turn_clearance: float = 0.15  # m: ... unless an obstacle point (seen or remembered) is this near its axle
    # Candidates for a fifth round, off (not tuned; round four's held-out stucks): the speed law creeps towards
    # its zero for ever (v 0.00x, never "stopped", so neither pass_stopped nor the turn acts), and an object
    # whose bottom edge is below the view is within turn_clearance although the body's front corners, 0.09 m
    # from the axle, sweep a smaller circle than its rear ones (0.13 m: the harness's DB18 body,
    # nav/closedloop/infractions.py).
    # Tried together on training layouts 0 and 37 (v_min 0.02, turn_clearance_ahead 0.11, turn_hold): the stuck
    # became a collision, the body swinging into the duckiebot it turned beside; not frozen.
    v_min: float = 0.0  # a commanded v below this is 0: stopped
    turn_clearance_ahead: float = 0.15  # m: turn_clearance for the points ahead of the axle
    turn_hold: bool = False  # a turn in place keeps the side it started on while the robot stands
    # ... and for what those tries showed: the swept arc checked for the whole body (vitjax/swept_path.py's
    # body_clearance: the rear corners' swing in a hard turn too), not only for points ahead along the arc; off,
    # not yet driven.
    swept_body: bool = False
    body_front: float = 0.09  # m ahead of the axle (the DB18's 0.066 and a margin), for swept_body
    body_rear: float = 0.13  # m behind it (0.114 and a margin)
    period: float = 1.0 / 30.0  # s between frames (the loop's control period)

    def __post_init__(self):
        if self.law not in ("tracking", "pursuit"):
            raise ValueError(f"law must be 'tracking' or 'pursuit', got {self.law!r}")
        if self.swept_horizon < self.slow:  # a free arc must not slow the robot
            raise ValueError(f"swept_horizon {self.swept_horizon} must be at least slow {self.slow}")

    def camera(self) -> dict:
        return {"height": self.camera_height, "tilt_deg": self.camera_tilt_deg,
                "fov_y_deg": self.camera_fov_y_deg, "forward": self.camera_forward}


def initial_state(p: GroundParams):
    """The robot centred in its lane, heading along it, not passing, at rest."""
    lane = jnp.asarray([p.lane_width / 2, 0, 0, 0, 0, 0, p.period], jnp.float32)
    return jnp.concatenate([lane, obstacle_memory.empty().ravel()])


def with_elapsed(phi, seconds):
    """phi with the time from the previous frame to the next one set to `seconds` (the harness: frames held /
    frame rate; the robot loop: the measured time between the two frames)."""
    return jnp.asarray(phi, jnp.float32).at[6].set(seconds)


def _predicted(phi, p: GroundParams):
    """The previous lane model moved into this frame by the previous command over its elapsed time
    (small-angle motion)."""
    a, b, c = phi[0], phi[1], phi[2]
    ds = p.speed_gain * phi[4] * phi[6]  # m driven
    dth = p.yaw_gain * phi[5] * phi[6]  # rad turned (left +)
    # the x^2 term is weakly seen over the band: without lines bending it, it fades (roads are mostly straight)
    fade = p.curvature_fade ** (phi[6] / p.period)
    return jnp.stack([a + b * ds + c * ds * ds, b + 2 * c * ds - dth, c * fade]), ds


def _fit(x, y, offset, weight, prior_model, p: GroundParams):
    """Weighted least squares of y - offset = a + b x + c x^2 with a prior -> (3,) model; two passes."""
    basis = jnp.stack([jnp.ones_like(x), x, x * x], axis=-1)  # (n, 3)
    target = y - offset

    def solve(w):
        normal = (basis * w[:, None]).T @ basis + p.prior * jnp.eye(3)
        rhs = (basis * w[:, None]).T @ target + p.prior * prior_model
        return jnp.linalg.solve(normal, rhs)

    first = solve(weight)
    residual = target - basis @ first
    return solve(weight / (1.0 + (residual / p.robust) ** 2))


def _centre(model, x, offset):
    """The lateral position (m) at x of the line `offset` m left of the yellow, measured across the lane."""
    slope = model[1] + 2 * model[2] * x
    return model[0] + model[1] * x + model[2] * x * x + offset * jnp.sqrt(1.0 + slope * slope)


def _standing(class_map, names, ok_bottom):
    """(g, g) bool: the bottom patch of each column run of the `names` classes (where the object stands)."""
    hit = jnp.isin(class_map, jnp.asarray([CLASS_ID[n] for n in names]))
    below = jnp.concatenate([hit[1:], jnp.zeros_like(hit[:1])], axis=0)  # the patch under each
    return hit & ~below & ok_bottom


def _nearest(bx, by, on_obstacle, centre_offset, model, p: GroundParams):
    """Distance (m, 1e3 if none) of the nearest obstacle bottom edge within `corridor` of a lane centre. Beyond
    the band the lines were read in the lane goes on straight (a quadratic extrapolated past a curve's exit
    would bend the lane onto the objects of the other one)."""
    inside_band = jnp.minimum(bx, p.far)
    centre = _centre(model, inside_band, centre_offset) + (bx - inside_band) * (model[1] + 2 * model[2] * p.far)
    inside = on_obstacle & (jnp.abs(by - centre) < p.corridor)
    return jnp.min(jnp.where(inside, bx, 1e3))


def step(class_map, phi, p: GroundParams, v_max: float, omega_max: float, aspect: float, objects: bool = True):
    """(phi_next, out) for one (g, g) class map of a camera frame of width / height `aspect`. objects=False (lane
    following, whose masks ignore objects in the authors' forms too) reads the lines only: a yellow dash the
    segmenter calls a duck must not stop the robot (stopped, it sees the same frame for ever) or start a pass."""
    gh, gw = class_map.shape[-2:]
    cx, cy = camera.patch_ground_points(gh, gw, aspect, p.camera())  # (g, g) patch centres
    bx, by = camera.patch_ground_points(gh, gw, aspect, p.camera(), row_offset=1.0)  # (g, g) bottom edges
    band = np.isfinite(cx) & (cx >= p.near) & (cx <= p.far)
    cx, cy = np.nan_to_num(cx).ravel(), np.nan_to_num(cy).ravel()
    ok_bottom = np.isfinite(bx) & (bx > 0)
    nearest_seen = float(np.min(bx[ok_bottom]))  # m: the frame's bottom edge on the ground
    bx, by = np.nan_to_num(bx, nan=1e3), np.nan_to_num(by)

    predicted, ds = _predicted(phi, p)
    cm = class_map.reshape(-1)
    yellow = (cm == CLASS_ID["yellow-lane"]) & band.ravel()
    white = (cm == CLASS_ID["white-lane"]) & band.ravel()
    # Parallel lines lane_width apart are lane_width * sqrt(1 + slope^2) apart along y where the lane runs at
    # a slope to the robot (in curves 40 degrees and more): the predicted model's slope at each patch.
    across = p.lane_width * jnp.sqrt(1.0 + (predicted[1] + 2 * predicted[2] * cx) ** 2)  # (g*g,)
    # a white patch nearer our side than halfway to the other lane's outer line is our lane's right line
    ours = cy < predicted[0] + predicted[1] * cx + predicted[2] * cx * cx + across / 2
    offset = jnp.where(yellow, 0.0, jnp.where(ours, -across, across))
    model = _fit(jnp.asarray(cx), jnp.asarray(cy), offset, (yellow | white).astype(jnp.float32), predicted, p)

    half = p.lane_width / 2  # near the robot the lane runs nearly along x
    # what stands in a lane (duckies, duckiebots) is passed; a sign stands beside the road, where an
    # extrapolated lane can seem to run before a curve: it only slows the robot down
    road = _standing(class_map, ROAD_OBSTACLES, ok_bottom) & objects
    ahead = _nearest(bx, by, road, -half, model, p)
    other = _nearest(bx, by, road, half, model, p)
    signs = _standing(class_map, ("sign",), ok_bottom) & objects
    sign_ahead = _nearest(bx, by, signs, -half, model, p)
    sign_other = _nearest(bx, by, signs, half, model, p)

    # Only on a straight stretch, heading along it: in and before a curve the lane ahead is extrapolated, and
    # the objects beyond the curve would seem to be in it.
    straight = (jnp.abs(model[1]) < p.pass_max_slope) & (jnp.abs(2 * model[2]) < p.pass_max_curvature)
    # ... unless the object is so near that it stands where the lane is read (just past a curve's exit: else the
    # robot stops before it, or edges round it and turns back into it once it is out of view)
    stopped = (phi[4] <= 0.0) & p.pass_stopped  # the previous command: standing still
    trigger = (ahead < p.pass_trigger) & (other > ahead + p.pass_clear) & (straight | (ahead < p.pass_near) | stopped)
    pass_left = jnp.maximum(phi[3] - ds, jnp.where(trigger, ahead + p.pass_extra, 0.0))
    # a pass into something nearer than what it passes is called off: back to our lane (or stop before both)
    pass_left = jnp.where((other < ahead) & (other < p.slow), 0.0, pass_left)
    in_pass = pass_left > 0
    d_path = jnp.minimum(jnp.where(in_pass, other, ahead), jnp.where(in_pass, sign_other, sign_ahead))

    side = jnp.where(in_pass, 1.0, -1.0)  # the target lane's centre: half a lane left or right of the yellow
    if p.law == "pursuit":
        la = p.lookahead
        y_target = _centre(model, la, side * half)
        curvature = 2.0 * y_target / (la * la + y_target * y_target)
    else:  # "tracking": Kanayama's law on the centre's offset and heading at the axle, its curvature ahead
        y_target = _centre(model, 0.0, side * half)
        slope = model[1] + 2 * model[2] * p.preview
        kappa = 2 * model[2] / (1.0 + slope * slope) ** 1.5
        offset = jnp.clip(y_target, -p.max_offset, p.max_offset)  # a lane change at a bounded angle
        curvature = kappa + p.k_y * offset + p.k_h * jnp.sin(jnp.arctan(model[1]))
    if p.swept:  # what stands on the arc really driven, wherever the lane model puts it
        # this frame's obstacle points and those remembered out of view (moved by the previous command)
        dth = p.yaw_gain * phi[5] * phi[6]
        memory = obstacle_memory.moved(phi[7:].reshape(2, obstacle_memory.POINTS), ds, dth)
        memory = obstacle_memory.forget_seen(memory, obstacle_memory.in_view(memory, p.camera(), aspect,
                                                                             nearest_seen))
        obstacles = (road | signs).ravel()
        px = jnp.concatenate([jnp.asarray(bx.ravel()), memory[0]])
        py = jnp.concatenate([jnp.asarray(by.ravel()), memory[1]])
        hit = jnp.concatenate([obstacles, memory[0] < obstacle_memory.FAR / 2])
        candidates = jnp.concatenate([curvature[None], jnp.linspace(
            -p.swept_max_curvature, p.swept_max_curvature, p.swept_candidates)])  # (K,) 1/m
        if p.swept_body:  # plus the front overhang: the speed law's distances are from the axle to the object
            reach = p.body_front + swept_path.body_clearance(px, py, hit, candidates, p.body_front, p.body_rear,
                                                             p.half_width, p.swept_horizon, min_hits=p.min_hits)
            reach = reach.clip(max=p.swept_horizon)
        else:
            reach = swept_path.arc_clearance(px, py, hit, candidates, p.half_width, p.swept_horizon, p.min_hits)
        # a dodge stays on the road: the white lines are walls for every arc but the one the lane law wants
        walls = swept_path.arc_clearance(jnp.asarray(cx), jnp.asarray(cy), white, candidates, p.line_margin,
                                         p.swept_horizon, p.min_hits)
        # ... and an arc into ground the camera does not see is not known to be free
        seen = swept_path.arc_in_view(candidates, p.camera(), aspect, p.near, p.swept_horizon)
        reach = jnp.minimum(reach, jnp.minimum(walls, seen).at[0].set(p.swept_horizon))
        wanted = curvature
        curvature, clear = swept_path.choose_arc(wanted, candidates, reach, p.swept_need)
        # on the lane law's own arc, the nearer of the two; on a dodge, the arc driven (what stands in the lane
        # is then beside the path: counting it would stop the robot short of an object it is steering round)
        d_path = jnp.where(curvature == wanted, jnp.minimum(d_path, clear), clear)
        memory = obstacle_memory.nearest(memory, jnp.asarray(bx.ravel()), jnp.asarray(by.ravel()), obstacles)
    else:
        wanted, clear, memory = curvature, jnp.float32(p.swept_horizon), obstacle_memory.empty()
        px, py, hit = jnp.asarray(bx.ravel()), jnp.asarray(by.ravel()), (road | signs).ravel()
    # slower where the path bends hard (tight curves, recoveries): a held command turns the robot less far off
    v = v_max * jnp.clip((d_path - p.stop) / (p.slow - p.stop), 0.0, 1.0) / (1.0 + p.curve_slow * jnp.abs(curvature))
    v = jnp.where(v < p.v_min, 0.0, v)
    omega = jnp.clip(p.speed_gain * v * curvature / p.yaw_gain, -omega_max, omega_max)
    # stopped: stand still, or (turn_stopped) turn in place towards the lane, which brings a remembered object
    # back into view (where pass_stopped can act on it) or the robot back along its lane, if nothing is so near
    # that the turning body would touch it
    clearance = jnp.where(px > 0, p.turn_clearance_ahead, p.turn_clearance)  # (n,) m
    room = jnp.all(~hit | (jnp.hypot(px, py) > clearance))
    # turn_hold: a turn once started keeps its side while the robot stands (with the lines out of view, the lane
    # law's sign flips from frame to frame and the robot rocks where it stands)
    turning = (phi[4] <= 0.0) & (phi[5] != 0.0) & p.turn_hold
    turn_side = jnp.where(turning, jnp.sign(phi[5]), jnp.sign(wanted))
    turn = jnp.where(room, turn_side * min(p.turn_stopped, omega_max), 0.0)
    omega = jnp.where(v > 0, omega, turn)

    lines = (yellow | white).reshape(gh, gw).astype(jnp.float32)
    left = lines * (cy.reshape(gh, gw) > 0)
    right = lines * (cy.reshape(gh, gw) <= 0)
    phi_next = jnp.concatenate([model, jnp.stack([pass_left, v, omega, jnp.float32(p.period)]),
                                memory.ravel()]).astype(jnp.float32)
    out = {"left": left, "right": right, "left_energy": jnp.sum(left), "right_energy": jnp.sum(right),
           "steer": y_target, "curvature": curvature, "v": v, "omega": omega, "lane_model": model,
           "obstacle_ahead_m": ahead, "obstacle_other_m": other, "passing": in_pass,
           "arc_clear_m": clear, "dodging": curvature != wanted}
    return phi_next, out
