"""Lane geometry, infraction detection and lap counting for closed-loop evaluation (no simulator needed).

    track = Track.from_map("sim/maps/vitjax_loop.yaml")
    s, u = track.project(x, z)             # arclength along the loop (m), lateral offset from the road axis
    x, z, a = track.lane_pose(s, +1)       # painted right-lane centre pose, outer (+1) or inner (-1) loop
    line = track.centre_line(+1)           # that lane centre as a closed polyline with headings, curvature
    minor = MinorDetector(track, +1, allow_yellow=False); event = minor.update(t, x, z, angle)
    major = MajorDetector(contact_is_minor=False); reason = major.update(t, info, progress)

Geometry (map files of sim/maps): every road tile is written KIND/D with D the heading (N/E/S/W) of a
robot driving it counter-clockwise = the outer loop; x grows with the tile column, z with the row, heading
a points along (cos a, -sin a). For progress the road axis is a closed polyline: straight tiles through
the tile centre, curves as quarter circles of radius 0.5 tile around the corner shared by the entry and
exit edges.

Painted lines, measured on a 4096x3072 top-down render of both maps (gym-duckietown's 'photos' textures;
what the camera and the labels see; `python -m nav.closedloop.painted_lines --size 4096x3072`, 1.4 mm per
pixel, medians over the 10 + 14 straight and 8 + 4 curve tiles; tests/test_painted_lines.py re-measures
and checks these constants). Straight tiles (STRAIGHT_LINES): the yellow dashes are not on the
tile axis but 0.013 tile (7.6 mm) right of it (of the outer direction), the white middles at +0.457 and
-0.463, so the outer lane is 0.444 tile wide and the inner one 0.476. Curves bulge outward: the middles of
the yellow and far-white lines and the near white (its lane-side edge minus half the 0.078-tile tape) lie at
the radii of CURVE_LINES around the corner, by angle from the outer direction's entry edge. gym-duckietown's
curve_right texture is curve_left's rotated, not mirrored, so a right curve has the left curve's radii at
90 degrees minus the angle; its yellow meets the straights' with a 1.4 cm step.

Lane centre (the reference for recovery poses and the privileged driver): the middle between the middles of
the yellow and the white line of that lane, smoothed over +-10 cm to spread the steps between tile textures
(within 5 mm of the exact middle, 8 mm next to curve_right's step). It is not the simulator's lane curve
(get_lane_pos2's Bezier curves, at +-0.2 tile on straights): that one lies 2.0 cm (outer lane) and 1.5 cm
(inner) towards the yellow on straights, up to 4.5 cm on the outside of curve_left tiles and 7 cm on the
outside of curve_right ones, whose Bezier control points are not symmetric (measured with set_pose;
tests/test_privileged.py).

A footprint CROSSES a line when a corner of the 0.13 x 0.18 m body (true width, not the simulator's 0.15 m
collision buffer; the geometric centre is 0.024 m behind the axle point) passes the middle of the painted
line, i.e. a wheel is on it. A corner on a tile that is not the robot's road (off the road, or another
stretch of it across a hairpin) has crossed the white line.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import yaml

HEADINGS = {"N": (0, -1), "E": (1, 0), "S": (0, 1), "W": (-1, 0)}  # (dx, dz) in tile units
# Straight tiles: line middles, tiles from the tile axis, + = right of the outer driving direction.
STRAIGHT_LINES = {"yellow": 0.013, "white_right": 0.457, "white_left": -0.463}
# curve_left tiles: radii (tiles) around the corner at 0, 5, .., 90 degrees from the entry edge (median over
# the tiles of the line texels' middle on each ray, smoothed over +-3 degrees; yellow across dash gaps
# interpolated). white_in: the near white's lane-side edge minus half the tape width (it is a corner
# triangle, its middle is cut off by the tile edges).
CURVE_PHI = np.arange(0.0, 91.0, 5.0)
CURVE_LINES = {
    "yellow": np.array([0.511, 0.511, 0.512, 0.514, 0.529, 0.534, 0.556, 0.566, 0.575, 0.584,
                        0.581, 0.573, 0.558, 0.550, 0.541, 0.524, 0.518, 0.516, 0.516]),
    "white_out": np.array([0.947, 0.951, 0.962, 0.979, 1.002, 1.017, 1.033, 1.056, 1.091, 1.089,
                           1.087, 1.058, 1.030, 1.012, 1.002, 0.979, 0.961, 0.953, 0.951]),
    "white_in": np.array([0.060, 0.065, 0.059, 0.052, 0.048, 0.045, 0.042, 0.041, 0.040, 0.040,
                          0.040, 0.040, 0.041, 0.044, 0.046, 0.049, 0.054, 0.055, 0.054]),
}
ROBOT_WIDTH, ROBOT_LENGTH = 0.13, 0.18
CENTRE_AHEAD = 0.066 - ROBOT_LENGTH / 2  # geometric centre relative to the axle point cur_pos (m)


class MapError(ValueError):
    """A map file that cannot be turned into one closed loop (one-line message)."""


def left_of(d):
    return (d[1], -d[0])  # E -> N -> W -> S: +90 degrees, counter-clockwise seen from above


def right_of(d):
    return (-d[1], d[0])


def heading_angle(dx: float, dz: float) -> float:
    return math.atan2(-dz, dx)


@dataclasses.dataclass
class Track:
    """The road axis of a one-loop map as a closed polyline in metres, ordered along the outer loop."""

    points: np.ndarray  # (n, 2) polyline vertices (x, z), m; segment i runs points[i] -> points[i+1 mod n]
    tiles: list  # [(i, j, turn)] in outer-loop order, turn "straight" | "left" | "right" (outer direction)
    tile_size: float
    grid: tuple  # (width, height) in tiles
    cells: dict = dataclasses.field(default_factory=dict)  # (i, j) -> (index in tiles, turn, d_in, d_out)
    _cache: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)  # lane centres

    @classmethod
    def from_map(cls, path: str, per_tile: int = 24) -> "Track":
        try:
            with open(path) as fh:
                spec = yaml.safe_load(fh)
            rows, size = spec["tiles"], float(spec.get("tile_size", 0.585))
        except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
            raise MapError(f"cannot read map {path}: {' '.join(str(e).split())[:200]}") from None
        kinds = {}
        for j, row in enumerate(rows):
            for i, cell in enumerate(row):
                kind, _, d = str(cell).strip().partition("/")
                if kind.startswith(("straight", "curve")):
                    if d not in HEADINGS:
                        raise MapError(f"{path}: road tile ({i}, {j}) {cell!r} has no driving heading /N/E/S/W")
                    kinds[(i, j)] = (kind, HEADINGS[d])
        if not kinds:
            raise MapError(f"{path}: no road tiles")
        start = min(kinds, key=lambda c: (c[1], c[0]))
        order, pts, cell, cells = [], [], start, {}
        while True:
            kind, d_in = kinds[cell]
            turn = {"curve_left": "left", "curve_right": "right"}.get(kind, "straight")
            d_out = left_of(d_in) if turn == "left" else right_of(d_in) if turn == "right" else d_in
            c = np.array([cell[0] + 0.5, cell[1] + 0.5])
            p0, p1 = c - 0.5 * np.array(d_in), c + 0.5 * np.array(d_out)
            t = np.arange(per_tile) / per_tile
            if turn == "straight":
                seg = p0 + t[:, None] * (p1 - p0)
            else:  # quarter circle around the corner shared by the entry and exit edges
                o = c - 0.5 * np.array(d_in) + 0.5 * np.array(d_out)
                e0, e1 = (p0 - o) / 0.5, (p1 - o) / 0.5
                ang = t * math.pi / 2
                seg = o + 0.5 * (np.cos(ang)[:, None] * e0 + np.sin(ang)[:, None] * e1)
            cells[cell] = (len(order), turn, d_in, d_out)
            order.append((cell[0], cell[1], turn))
            pts.append(seg)
            cell = (cell[0] + d_out[0], cell[1] + d_out[1])
            if cell == start:
                break
            if cell not in kinds or len(order) > len(kinds):
                raise MapError(f"{path}: the road leaving tile {order[-1][:2]} does not close into a loop")
        if len(order) != len(kinds):
            raise MapError(f"{path}: {len(kinds) - len(order)} road tiles are not on the loop")
        width = max(len(r) for r in rows)
        return cls(np.concatenate(pts) * size, order, size, (width, len(rows)), cells)

    # ---- queries ----------------------------------------------------------------------------------
    @property
    def _segments(self):
        a = self.points
        b = np.roll(a, -1, axis=0)
        lengths = np.linalg.norm(b - a, axis=1)
        return a, b, lengths, np.concatenate([[0.0], np.cumsum(lengths)[:-1]])

    @property
    def length(self) -> float:
        return float(self._segments[2].sum())

    def project(self, x: float, z: float) -> tuple[float, float]:
        """(s, u): arclength (m, 0..length) of the nearest axis point along the outer loop, and the signed
        lateral offset (m, + = right of the outer driving direction)."""
        a, b, lengths, cum = self._segments
        p = np.array([x, z], float)
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / lengths**2, 0.0, 1.0)
        q = a + t[:, None] * ab
        k = int(np.argmin(np.linalg.norm(p - q, axis=1)))
        tangent = ab[k] / lengths[k]
        u = float(np.dot(p - q[k], right_of(tangent)))
        return float(cum[k] + t[k] * lengths[k]), u

    def lane_pose(self, s: float, direction: int) -> tuple[float, float, float]:
        """Painted lane-centre pose (x, z, angle) at axis arclength s; direction +1 = outer, -1 = inner."""
        a, b, lengths, cum = self._segments
        s = s % self.length
        k = int(np.searchsorted(cum, s, side="right") - 1)
        f = (s - cum[k]) / lengths[k]
        c = self._centre_offsets(direction)
        n = len(self.points)
        q = (1 - f) * c[k] + f * c[(k + 1) % n]
        d = direction * (c[(k + 1) % n] - c[k])
        return float(q[0]), float(q[1]), heading_angle(d[0], d[1])

    def centre_line(self, direction: int) -> dict:
        """The painted lane centre of `direction` as a closed polyline in driving order: {'points' (n, 2) m,
        's_axis' (n,) axis arclength of each point, 'heading' (n,) rad of the segment leaving it,
        'curvature' (n,) 1/m (+ = turning left; raw, vertex by vertex: smooth it before steering with it),
        'arc' (n,) arclength along this line, 'length'}."""
        key = ("line", direction)
        if key not in self._cache:
            c = self._centre_offsets(direction)
            cum = self._segments[3]
            if direction < 0:  # driving order: the inner loop runs the vertices backwards
                c, cum = c[::-1], cum[::-1]
            seg = np.roll(c, -1, axis=0) - c
            seglen = np.linalg.norm(seg, axis=1)
            heading = np.arctan2(-seg[:, 1], seg[:, 0])
            turn = (heading - np.roll(heading, 1) + math.pi) % (2 * math.pi) - math.pi  # at each vertex
            curvature = turn / (0.5 * (seglen + np.roll(seglen, 1)))
            self._cache[key] = {"points": c, "s_axis": cum, "heading": heading, "curvature": curvature,
                                "arc": np.concatenate([[0.0], np.cumsum(seglen)[:-1]]),
                                "length": float(seglen.sum())}
        return self._cache[key]

    def _lines(self, index: int, p: np.ndarray):
        """Line middles at the point p (tiles) of the k-th road tile as offsets (tiles) from the road axis,
        + = right of the outer direction: (u of p, yellow, white_right, white_left)."""
        cx, cz, turn = self.tiles[index]
        _, _, d_in, d_out = self.cells[(cx, cz)]
        c = np.array([cx, cz]) + 0.5
        if turn == "straight":
            return (float(np.dot(p - c, right_of(d_in))), STRAIGHT_LINES["yellow"],
                    STRAIGHT_LINES["white_right"], STRAIGHT_LINES["white_left"])
        o = c - 0.5 * np.array(d_in) + 0.5 * np.array(d_out)  # the corner the road turns around
        v = p - o
        phi = math.degrees(math.atan2(abs(np.dot(v, d_in)), abs(np.dot(v, d_out))))  # 0 at entry edge
        r = float(np.hypot(*v))
        if turn == "left":  # right of the outer direction = outward
            ry, ro, ri = (float(np.interp(phi, CURVE_PHI, CURVE_LINES[n])) for n in
                          ("yellow", "white_out", "white_in"))
            return r - 0.5, ry - 0.5, ro - 0.5, ri - 0.5
        # curve_right's texture is curve_left's turned by 90 degrees: its angles run the other way round
        ry, ro, ri = (float(np.interp(90.0 - phi, CURVE_PHI, CURVE_LINES[n])) for n in
                      ("yellow", "white_out", "white_in"))
        return 0.5 - r, 0.5 - ry, 0.5 - ri, 0.5 - ro

    def _centre_offsets(self, direction: int) -> np.ndarray:
        """(n, 2) painted lane-centre points beside each axis vertex (outer-loop order)."""
        key = ("centre", direction)
        if key not in self._cache:
            per_tile = len(self.points) // len(self.tiles)
            pts = self.points / self.tile_size
            offsets, normals = [], []
            for k, q in enumerate(pts):
                index = k // per_tile
                cx, cz, turn = self.tiles[index]
                _, _, d_in, d_out = self.cells[(cx, cz)]
                if turn == "straight":
                    normal = np.array(right_of(d_in), float)
                else:  # radial: outward for a left turn, inward for a right one
                    o = np.array([cx, cz]) + 0.5 - 0.5 * np.array(d_in) + 0.5 * np.array(d_out)
                    normal = (q - o) / np.linalg.norm(q - o) * (1 if turn == "left" else -1)
                # step a hair into the tile: vertex 0 of a tile lies on its entry edge
                _, yellow, right, left = self._lines(index, q + 1e-6 * np.array(d_in))
                offsets.append((yellow + (right if direction > 0 else left)) / 2)
                normals.append(normal)
            # The paint steps by up to 1 cm where two tile textures meet (curve_right's yellow, a curve's
            # whites): a Hann window over +-4 vertices (+-10 cm) spreads a step into a ~5 degree bend
            # instead of a kink, at the cost of <= 5 mm from the exact middle next to the step.
            window = np.hanning(11)[1:-1]
            o = np.array(offsets)
            o = sum(w * np.roll(o, k - 4) for k, w in enumerate(window / window.sum()))
            self._cache[key] = (pts + o[:, None] * np.array(normals)) * self.tile_size
        return self._cache[key]

    def painted_lines(self) -> dict:
        """The modelled line middles, for drawing: {'yellow' | 'white_right' | 'white_left': [(m, 2) array
        in metres per road tile]} (right / left of the outer direction)."""
        out = {"yellow": [], "white_right": [], "white_left": []}
        for cx, cz, turn in self.tiles:
            _, _, d_in, d_out = self.cells[(cx, cz)]
            c = np.array([cx, cz]) + 0.5
            if turn == "straight":
                t = np.linspace(-0.5, 0.5, 2)[:, None] * np.array(d_in)
                for name in out:
                    out[name].append((c + t + STRAIGHT_LINES[name] * np.array(right_of(d_in))) * self.tile_size)
                continue
            o = c - 0.5 * np.array(d_in) + 0.5 * np.array(d_out)
            phi = np.radians(np.arange(0.0, 90.5, 1.0))
            rays = np.cos(phi)[:, None] * -np.array(d_out) + np.sin(phi)[:, None] * np.array(d_in)
            radii = {n: np.interp(np.degrees(phi) if turn == "left" else 90.0 - np.degrees(phi), CURVE_PHI,
                                  CURVE_LINES[n]) for n in CURVE_LINES}
            right, left = ("white_out", "white_in") if turn == "left" else ("white_in", "white_out")
            for name, key in (("yellow", "yellow"), ("white_right", right), ("white_left", left)):
                out[name].append((o + radii[key][:, None] * rays) * self.tile_size)
        return out

    def road_coords(self, x: float, z: float, home=None):
        """Painted-line frame of the tile under (x, z): (u, white_right, white_left) in metres, u = signed
        offset from the middle of the yellow line (+ = right of the outer driving direction), the whites'
        middles at white_right > 0 and white_left < 0. None when the tile is not road, or (given `home`,
        the robot's own tile) not home or its neighbour along the loop."""
        cell = (int(x // self.tile_size), int(z // self.tile_size))
        if cell not in self.cells:
            return None
        k = self.cells[cell][0]
        if home is not None and home in self.cells:
            gap = abs(k - self.cells[home][0])
            if min(gap, len(self.tiles) - gap) > 1:
                return None
        u, yellow, right, left = self._lines(k, np.array([x, z]) / self.tile_size)
        t = self.tile_size
        return (u - yellow) * t, (right - yellow) * t, (left - yellow) * t


class Progress:
    """Unwrapped progress (m) along the driving direction; laps = progress // length."""

    def __init__(self, track: Track, direction: int, s0: float):
        self.track, self.direction, self.s, self.value = track, direction, s0, 0.0

    def update(self, s: float) -> float:
        half = self.track.length / 2
        delta = (s - self.s + half) % self.track.length - half  # shortest way round
        self.s = s
        self.value += self.direction * delta
        return self.value

    @property
    def laps(self) -> int:
        return int(self.value // self.track.length)


def footprint(x: float, z: float, angle: float) -> np.ndarray:
    """(4, 2) world (x, z) corners of the robot body whose axle point is at (x, z), heading `angle`."""
    f = np.array([math.cos(angle), -math.sin(angle)])
    r = np.array([math.sin(angle), math.cos(angle)])  # right of the heading
    c = np.array([x, z]) + CENTRE_AHEAD * f
    return np.array([c + sf * ROBOT_LENGTH / 2 * f + sr * ROBOT_WIDTH / 2 * r
                     for sf in (1, -1) for sr in (1, -1)])


class MinorDetector:
    """Counts line crossings of a robot driving `direction` (+1 outer, -1 inner) on `track`, one per
    excursion: an excursion starts when a body corner passes the middle of the white line on the robot's
    side or of the yellow line (unless allow_yellow: then the far white line), and ends only once every
    corner is back inside by `hysteresis` m, so jitter on a line counts once. An excursion that turns into
    a major infraction is not also a minor one (call `cancel()`)."""

    def __init__(self, track: Track, direction: int, allow_yellow: bool = False, hysteresis: float = 0.01):
        self.track, self.direction = track, direction
        self.allow_yellow, self.hysteresis = allow_yellow, hysteresis
        self.count, self.open = 0, None

    def margin(self, x: float, z: float, angle: float) -> float:
        """Smallest distance (m) from a body corner to a forbidden line; negative = crossing it."""
        home = (int(x // self.track.tile_size), int(z // self.track.tile_size))
        worst = math.inf
        for cx, cz in footprint(x, z, angle):
            rc = self.track.road_coords(cx, cz, home)
            if rc is None:
                return -1.0  # past the white line, off the robot's road
            u, right, left = rc
            if self.direction < 0:  # mirror: the robot's right is the outer direction's left
                u, right, left = -u, -left, -right
            worst = min(worst, right - u, u - left if self.allow_yellow else u)
        return worst

    def update(self, t: float, x: float, z: float, angle: float):
        """-> 'line' when an excursion starts (counted), else None."""
        m = self.margin(x, z, angle)
        if self.open is None and m < 0:
            self.open = t
            self.count += 1
            return "line"
        if self.open is not None and m > self.hysteresis:
            self.open = None
        return None

    def end(self) -> None:
        """Close the open excursion as it stands (a lap ends): a corner still over the line starts a new
        one, and is counted, at the next update."""
        self.open = None

    def cancel(self) -> None:
        """The open excursion became a major infraction: it is not also a minor one."""
        if self.open is not None:
            self.count -= 1
            self.open = None


class MajorDetector:
    """Major infractions (a human would step in): off the road, collision, stuck.

    - off-road: info['on_road'] false (a wheel or the front point off the drivable tiles);
    - collision: with contact_is_minor (obstacle scene) a contact that clears within `contact_s` seconds
      is light (-> 'contact', minor); one lasting longer is major. Otherwise any collision is major;
    - stuck: progress has not reached a new maximum (+`stuck_m`) for `stuck_s` seconds (blocked, spinning
      or driving the wrong way).
    update() returns 'off-road' | 'collision' | 'stuck' (major), 'contact' (minor) or None. A major
    latches: nothing more is reported until restart() (the harness recovers the robot, then restarts)."""

    def __init__(self, contact_is_minor: bool = False, contact_s: float = 0.5, stuck_s: float = 4.0,
                 stuck_m: float = 0.05):
        self.contact_is_minor, self.contact_s = contact_is_minor, contact_s
        self.stuck_s, self.stuck_m = stuck_s, stuck_m
        self.count = self.contacts = 0
        self.restart(0.0, 0.0)

    def restart(self, t: float, progress: float) -> None:
        """After a recovery (or at the start): fresh contact and stuck clocks."""
        self.contact_since, self.latched = None, False
        self.best, self.best_t = progress, t

    def update(self, t: float, info: dict, progress: float):
        reason = None if self.latched else self._check(t, info, progress)
        if reason not in (None, "contact"):
            self.count += 1
            self.latched = True
        return reason

    def _check(self, t, info, progress):
        if progress > self.best + self.stuck_m:
            self.best, self.best_t = progress, t
        if not info.get("on_road", True):
            return "off-road"
        if info.get("collision"):
            if not self.contact_is_minor:
                return "collision"
            if self.contact_since is None:
                self.contact_since = t
            elif t - self.contact_since > self.contact_s:
                return "collision"
        elif self.contact_since is not None:
            self.contact_since = None
            self.contacts += 1
            return "contact"
        if t - self.best_t > self.stuck_s:
            return "stuck"
        return None
