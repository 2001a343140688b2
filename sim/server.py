"""gym-duckietown server: runs INSIDE the simulator venv, spoken to over its stdin/stdout pipes.

Started by sim/client.py (never by hand in normal use). To try it by hand:
    .simvenv/bin/python sim/server.py < requests.bin > replies.bin
Framing is sim/protocol.py. Imports only stdlib, numpy, cv2 and gym_duckietown (no jax, no project
packages): the simulator needs numpy 1.23, which cannot live next to JAX.

It starts its own Xvfb on a free display (-displayfd) and exits when stdin closes, when its parent
process goes away (polled), or on "close"; Xvfb dies with it (PR_SET_PDEATHSIG).
Commands ({"cmd": ..., args}; replies carry "frame" (H, W, 3) uint8 RGB and/or "labels" (H, W) uint8):
    open      map, width, height, domain_rand, seed, max_steps, frame_rate, distortion (the fisheye camera)
                                                                           -> meta (tiles, objects)
    reset     seed (int|None), pose {x, z, angle} (optional)               -> frame, info
    step      v, omega: DuckietownEnv's [v, omega] command, one 1/frame_rate s step -> frame, info
              (render: false -> info only: the physics without the camera render, for pose-reading drivers)
              (measured: ground speed 0.70 v m/s, yaw rate 0.44 omega rad/s, + = left)
    set_pose  x, z (metres), angle (rad)                                   -> frame, info
    sample_pose seed, max_offset (m), max_heading (rad)                    -> frame, info
    sample_approach seed, min_before, max_before (m), max_offset (m, towards the other lane), max_heading
              (rad): a pose on a lane before a road object (a duckie or duckiebot on a road tile)  -> frame, info
    dress_objects seed, scale, tint: each object drawn at a random size (factor in [1/(1+scale), 1+scale]) and
              colour (each channel of the light on it times [1-tint, 1+tint]); render and labels only, the
              collision boxes stay; seed None undoes it                    -> objects
    labels                                                                 -> labels
    render    segment (bool): the simulator's own segment render (debug)   -> frame
    top_down  width, height (optional; default 800x600)                   -> frame (whole map)
    objects / set_object index, visible, x, z, angle                       -> objects
    meta      map, tiles, objects, camera model (height, tilt, fov) now    -> meta
    close
Poses are the simulator's: x (m) grows with the tile column i, z (m) with the tile row j (tile (i, j)
covers [i, i+1) x [j, j+1) times 0.585 m); heading `angle` points along (cos a, -sin a) in (x, z), so
a = 0 drives towards +x (east), pi/2 towards -z (north, up the rows), -pi/2 towards +z (south).
Lane pose: dist > 0 = right of the right-lane centre, angle_rad > 0 = heading to the right of the lane.
"""
from __future__ import annotations

import math
import os
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import protocol  # noqa: E402  (sibling files; the server runs as a script, not as a package)
from xvfb import start_xvfb, watch_parent  # noqa: E402

MAPS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "maps")


def _tinted(render_mesh, tint):
    """render_mesh with the scene light's diffuse and ambient colour times `tint` (3,) while it draws; the label
    pass draws with its lights off (sim/labelpass.py), so the labels do not change."""

    def render(segment, enable_leds):
        from pyglet import gl

        saved = {which: (gl.GLfloat * 4)() for which in (gl.GL_DIFFUSE, gl.GL_AMBIENT)}
        for which, buf in saved.items():
            gl.glGetLightfv(gl.GL_LIGHT0, which, buf)
            gl.glLightfv(gl.GL_LIGHT0, which, (gl.GLfloat * 4)(*(np.array(buf[:3]) * tint), buf[3]))
        try:
            render_mesh(segment, enable_leds)
        finally:
            for which, buf in saved.items():
                gl.glLightfv(gl.GL_LIGHT0, which, buf)

    return render


class Sim:
    """One DuckietownEnv plus our label renderer and pose helpers."""

    def __init__(self, map="vitjax_loop", width=640, height=480, domain_rand=False, seed=0,
                 max_steps=100000, frame_rate=30.0, distortion=False):
        import shims

        name = map
        if map.endswith(".yaml") or os.sep in map:
            if not os.path.isfile(map):
                raise ValueError(f"map file not found: {map}")
            name = shims.register_map(map)
        elif os.path.isfile(os.path.join(MAPS_DIR, map + ".yaml")):
            shims.register_map(os.path.join(MAPS_DIR, map + ".yaml"))
        if not shims.map_exists(name):
            raise ValueError(f"unknown map {map!r}: not a .yaml file, not in sim/maps, "
                             "not a gym-duckietown map")
        for key, val in (("width", width), ("height", height)):
            if not isinstance(val, int) or not 16 <= val <= 2048:
                raise ValueError(f"bad {key} {val!r}: need an int in 16..2048")
        from gym_duckietown.envs import DuckietownEnv
        import labelpass

        self.env = DuckietownEnv(map_name=name, domain_rand=bool(domain_rand), camera_width=width,
                                 camera_height=height, seed=seed, max_steps=int(max_steps),
                                 frame_rate=float(frame_rate), distortion=bool(distortion))
        self.labeller = labelpass.LabelRenderer(self.env)
        self.done_code = "in-progress"
        self.top_down_buffers = {}  # (width, height) -> (multi fbo, final fbo, image array)

    # ---- poses -------------------------------------------------------------------------------------
    def _place(self, x, z, angle):
        """Teleport the robot to (x, 0, z), heading `angle`, at rest (dynamics state re-initialised)."""
        from gym_duckietown import simulator as S

        env = self.env
        env.cur_pos, env.cur_angle = np.array([float(x), 0.0, float(z)]), float(angle)
        q = env.cartesian_from_weird(env.cur_pos, env.cur_angle)
        p = S.get_DB18_nominal(delay=0.15)
        env.state = p.initialize(c0=(q, S.geometry.se2_from_linear_angular(np.array([0.0, 0.0]), 0.0)),
                                 t0=0)
        env.speed = 0.0

    def sample_pose(self, seed, max_offset=0.05, max_heading=0.3, tries=200):
        """A pose on a random drivable tile: right-lane centre + lateral offset + heading error."""
        from gym_duckietown import simulator as S

        env, rng = self.env, np.random.default_rng(seed)
        for _ in range(tries):
            tile = env.drivable_tiles[rng.integers(len(env.drivable_tiles))]
            i, j = tile["coords"]
            pos = np.array([(i + rng.uniform()) * env.road_tile_size, 0.0,
                            (j + rng.uniform()) * env.road_tile_size])
            point, tangent = env.closest_curve_point(pos, rng.uniform(0, 2 * math.pi))
            if point is None:
                continue
            heading = math.atan2(-tangent[2], tangent[0])  # get_dir_vec(a) = (cos a, 0, -sin a)
            pos = point + rng.uniform(-max_offset, max_offset) * S.get_right_vec(heading)
            angle = heading + rng.uniform(-max_heading, max_heading)
            if env._valid_pose(pos, angle):
                self._place(pos[0], pos[2], angle)
                return
        raise ValueError("no valid pose found on this map")

    def road_objects(self):
        """The static objects standing on a drivable tile (what a driver must pass)."""
        return [o for o in self.env.objects if o.static and self.env._drivable_pos(o.pos)]

    def sample_approach(self, seed, min_before=0.25, max_before=1.2, max_offset=0.3, max_heading=0.4, tries=200):
        """A pose on a random lane (the object's or the other) `min_before`..`max_before` m before a random road
        object, up to `max_offset` m towards the other lane (-0.05 the other way) and turned up to
        `max_heading`: the approaches, lane changes and returns a driver passing it goes through."""
        from gym_duckietown import simulator as S

        env, rng, objects = self.env, np.random.default_rng(seed), self.road_objects()
        if not objects:
            raise ValueError("this map has no road objects to approach")
        for _ in range(tries):
            o = objects[rng.integers(len(objects))]
            point, tangent = env.closest_curve_point(o.pos, rng.uniform(0, 2 * math.pi))
            if point is None:
                continue
            back = point - rng.uniform(min_before, max_before) * tangent  # straight back along that lane
            heading = math.atan2(-tangent[2], tangent[0])
            point, tangent = env.closest_curve_point(back, heading)
            if point is None:
                continue
            heading = math.atan2(-tangent[2], tangent[0])
            pos = point - rng.uniform(-0.05, max_offset) * S.get_right_vec(heading)  # + = left, the other lane
            angle = heading + rng.uniform(-max_heading, max_heading)
            if env._valid_pose(pos, angle):
                self._place(pos[0], pos[2], angle)
                return
        raise ValueError("no valid approach pose found on this map")

    def dress_objects(self, seed, scale=0.25, tint=0.35):
        """Random size and colour per object (render-only), or back to the map's (seed None)."""
        rng = None if seed is None else np.random.default_rng(seed)
        for o in self.env.objects:
            if not hasattr(o, "map_scale"):
                o.map_scale, o.map_render_mesh = o.scale, o.render_mesh
            if rng is None:
                o.scale, o.render_mesh = o.map_scale, o.map_render_mesh
                continue
            o.scale = o.map_scale * float(np.exp(rng.uniform(-1, 1) * math.log1p(scale)))
            o.render_mesh = _tinted(o.map_render_mesh, rng.uniform(1 - tint, 1 + tint, 3))

    # ---- observations ------------------------------------------------------------------------------
    def info(self) -> dict:
        from gym_duckietown import simulator as S
        from gym_duckietown.exceptions import NotInLane

        env = self.env
        pos, angle = env.cur_pos, env.cur_angle
        try:
            lp = env.get_lane_pos2(pos, angle)
            lane = {"dist": float(lp.dist), "angle_rad": float(lp.angle_rad), "dot_dir": float(lp.dot_dir)}
        except NotInLane:
            lane = None
        c = S._actual_center(pos, angle)
        f, r = S.get_dir_vec(angle), S.get_right_vec(angle)
        on_road = all(env._drivable_pos(p) for p in (c, c - 0.5 * S.ROBOT_WIDTH * r,
                                                     c + 0.5 * S.ROBOT_WIDTH * r,
                                                     c + 0.5 * S.ROBOT_LENGTH * f))
        collision = bool(env._collision(S.get_agent_corners(pos, angle)))
        return {"pos": [float(pos[0]), float(pos[2])], "angle": float(angle), "lane": lane,
                "on_road": bool(on_road), "collision": collision, "done": self.done_code != "in-progress",
                "done_code": self.done_code, "step": int(env.step_count), "time": float(env.timestamp),
                "speed": float(env.speed), "tile": [int(v) for v in env.get_grid_coords(pos)]}

    def objects(self):
        from labelpass import class_of_kind

        return [{"index": k, "kind": o.kind, "cls": class_of_kind(o.kind), "x": float(o.pos[0]),
                 "z": float(o.pos[2]), "angle": float(o.angle), "visible": bool(o.visible),
                 "height": float(o.scale * o.max_coords[1]),
                 # the collision box the simulator tests the robot against (x, z corners, m)
                 "corners": [[float(c[0]), float(c[-1])] for c in o.obj_corners],
                 "static": bool(o.static), "on_road": bool(self.env._drivable_pos(o.pos))}
                for k, o in enumerate(self.env.objects)]

    def meta(self):
        from gym_duckietown import simulator as S

        env = self.env
        # Camera model of _render_img (for projecting world points; see tests/test_sim_bridge.py).
        camera = {"height": float(env.cam_height), "tilt_deg": float(env.cam_angle[0]),
                  "fov_y_deg": float(env.cam_fov_y), "forward": float(S.CAMERA_FORWARD_DIST)}
        return {"camera": camera, "map_name": env.map_name, "map_file": env.map_file_path, "tile_size": env.road_tile_size,
                "grid": [env.grid_width, env.grid_height], "width": env.camera_width,
                "height": env.camera_height, "objects": self.objects(),
                "tiles": [[t["coords"][0], t["coords"][1], t["kind"], int(t["angle"])]
                          for t in env.grid if t is not None]}

    # ---- commands ----------------------------------------------------------------------------------
    def handle(self, cmd, a):
        env = self.env
        if cmd == "reset":
            if a.get("seed") is not None:
                env.seed(int(a["seed"]))
            # reset() sets the light with glLightfv(GL_POSITION), which OpenGL transforms by the current
            # modelview matrix, i.e. the camera of the previous render: lighting would depend on history.
            # An identity matrix (as in a fresh process) makes reset(seed) a function of the seed alone.
            from pyglet import gl

            env.shadow_window.switch_to()
            gl.glMatrixMode(gl.GL_MODELVIEW)
            gl.glLoadIdentity()
            env.reset()
            if a.get("pose"):
                self._place(a["pose"]["x"], a["pose"]["z"], a["pose"]["angle"])
            self.done_code = "in-progress"
            return {"info": self.info()}, {"frame": env.render_obs()}
        if cmd == "step":
            if a.get("render", True):
                obs, _, _, _ = env.step([float(a["v"]), float(a["omega"])])
            else:  # a driver that reads its pose, not the camera: the same physics, no camera render
                obs = None
                real_render, env.render_obs = env.render_obs, lambda segment=False: None
                try:
                    env.step([float(a["v"]), float(a["omega"])])
                finally:
                    env.render_obs = real_render
            self.done_code = env._compute_done_reward().done_code
            return {"info": self.info()}, ({"frame": obs} if obs is not None else {})
        if cmd in ("set_pose", "sample_pose", "sample_approach"):
            if cmd == "set_pose":
                self._place(a["x"], a["z"], a["angle"])
            elif cmd == "sample_pose":
                self.sample_pose(a.get("seed"), a.get("max_offset", 0.05), a.get("max_heading", 0.3))
            else:
                self.sample_approach(a.get("seed"), a.get("min_before", 0.25), a.get("max_before", 1.2),
                                     a.get("max_offset", 0.3), a.get("max_heading", 0.4))
            self.done_code = "in-progress"
            return {"info": self.info()}, {"frame": env.render_obs()}
        if cmd == "labels":
            return {}, {"labels": self.labeller.render()}
        if cmd == "render":
            return {}, {"frame": env.render_obs(segment=bool(a.get("segment", False)))}
        if cmd == "top_down":
            from gym_duckietown import simulator as S

            w, h = int(a.get("width") or S.WINDOW_WIDTH), int(a.get("height") or S.WINDOW_HEIGHT)
            if (w, h) == (S.WINDOW_WIDTH, S.WINDOW_HEIGHT):
                buffers = env.multi_fbo_human, env.final_fbo_human, env.img_array_human
            else:  # a sharper view (close-ups of infractions): our own buffers of that size, kept
                if not (16 <= w <= 4096 and 16 <= h <= 4096):
                    raise ValueError(f"bad top_down size {w}x{h}: each side must be 16..4096")
                if (w, h) not in self.top_down_buffers:
                    from gym_duckietown.graphics import create_frame_buffers

                    self.top_down_buffers[(w, h)] = (*create_frame_buffers(w, h, 4),
                                                     np.zeros((h, w, 3), np.uint8))
                buffers = self.top_down_buffers[(w, h)]
            img = env._render_img(w, h, *buffers, top_down=True)
            return {}, {"frame": img}
        if cmd == "set_object":
            o = env.objects[int(a["index"])]
            if "visible" in a:
                o.visible = bool(a["visible"])
            if "x" in a or "z" in a:  # render-only: collision boxes of static objects stay put
                o.pos = np.array([float(a.get("x", o.pos[0])), o.pos[1], float(a.get("z", o.pos[2]))])
            if "angle" in a:
                o.angle = float(a["angle"])
                o.y_rot = math.degrees(o.angle)
            return {"objects": self.objects()}, {}
        if cmd == "dress_objects":
            self.dress_objects(a.get("seed"), a.get("scale", 0.25), a.get("tint", 0.35))
            return {"objects": self.objects()}, {}
        if cmd == "meta":  # fresh: with domain_rand the camera is re-randomised on every reset
            return {"meta": self.meta()}, {}
        if cmd == "objects":
            return {"objects": self.objects()}, {}
        raise ValueError(f"unknown command {cmd!r}")


def one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return f"{type(e).__name__}: {text[:400]}"


def selftest() -> int:
    """`server.py --selftest` (setup.sh's smoke check): Xvfb, both shims, one frame, one label map."""
    t0 = time.time()
    xvfb = start_xvfb()
    try:
        import shims

        shims.apply()
        sim = Sim(map="vitjax_obstacles", width=160, height=120, domain_rand=True, seed=0)
        sim.handle("sample_pose", {"seed": 0})
        frame = sim.env.render_obs()
        seg = sim.env.render_obs(segment=True)  # crashed before the shims (list colour, randint)
        labels = sim.labeller.render()
        assert frame.shape == seg.shape == (120, 160, 3) and labels.shape == (120, 160), "bad shapes"
        assert set(np.unique(labels)) & {1, 2}, "no lane pixels in view"
        print(f"vitjax-sim selftest ok ({time.time() - t0:.1f} s, display {os.environ['DISPLAY']})",
              file=sys.__stderr__)
        return 0
    except Exception as e:
        print(f"vitjax-sim selftest FAILED: {one_line(e)}", file=sys.__stderr__)
        return 1
    finally:
        xvfb.terminate()


def main():
    if sys.argv[1:] == ["--selftest"]:
        report = os.fdopen(os.dup(2), "w")
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)  # hide the simulator's chatter, keep our one-line verdict
        os.dup2(devnull, 2)
        sys.__stderr__ = report
        code = selftest()
        report.flush()
        os._exit(code)
    # Keep the real stdout for the protocol; everything the libraries print goes to stderr (a log).
    out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)
    inp = os.fdopen(0, "rb", buffering=0)

    def read_exact(n):
        buf = bytearray()
        while len(buf) < n:
            chunk = inp.read(n - len(buf))
            if not chunk:
                raise EOFError
            buf += chunk
        return bytes(buf)

    def send(header, arrays=None):
        out.write(protocol.encode(header, arrays))

    threading.Thread(target=watch_parent, args=(os.getppid(),), daemon=True).start()
    xvfb, sim = None, None
    try:
        xvfb = start_xvfb()
        import shims

        shims.apply()
        send({"ok": True, "hello": "vitjax-sim", "pid": os.getpid(), "display": os.environ["DISPLAY"]})
        while True:
            try:
                req, _ = protocol.decode(read_exact)
            except EOFError:
                break
            cmd = req.pop("cmd", None)
            if cmd == "close":
                send({"ok": True})
                break
            try:
                if cmd == "open":
                    sim = Sim(**req)
                    send({"ok": True, "meta": sim.meta()})
                elif sim is None:
                    raise ValueError(f"command {cmd!r} before open")
                else:
                    header, arrays = sim.handle(cmd, req)
                    send(dict(header, ok=True), arrays)
            except (BrokenPipeError, EOFError):
                raise
            except Exception as e:  # one-line error back to the client; the server stays usable
                import traceback

                traceback.print_exc()
                send({"ok": False, "error": one_line(e)})
    except (BrokenPipeError, EOFError):
        pass
    except Exception as e:
        try:
            send({"ok": False, "error": one_line(e), "fatal": True})
        except OSError:
            pass
    finally:
        if xvfb is not None:
            xvfb.terminate()
            try:
                xvfb.wait(timeout=2.0)  # reap it here rather than leave a zombie for init
            except Exception:
                xvfb.kill()
        # Skip interpreter teardown: pyglet/GL destructors can hang once the X server is gone.
        os._exit(0)


if __name__ == "__main__":
    main()
