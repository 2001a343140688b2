"""Painted lane lines of the road tiles, measured on the simulator's top-down render: the table of
nav/closedloop/infractions.py (STRAIGHT_LINES, CURVE_PHI, CURVE_LINES), regenerated.

    .venv/bin/python -m nav.closedloop.painted_lines --maps vitjax_loop vitjax_obstacles --size 4096x3072 \
        --json lines.json      # ~40 s on 2 cores; prints the table in the constants' form, then a notes line

    from nav.closedloop.painted_lines import measure
    table = measure(("vitjax_loop", "vitjax_obstacles"), (4096, 3072))   # needs the simulator venv
    table["straight"]["yellow"], table["curve"]["white_out"]             # tiles, as in infractions.py

tests/test_painted_lines.py regenerates the table (at 2048x1536, within 0.002 tile of 4096x3072) and checks
the committed constants against it; it also runs the measurement on a synthetic render painted from the
constants, which must give them back (the conventions as infractions.py reads them).

Render. One SimClient per map (no domain randomisation: gym-duckietown's 'photos' textures, tile colour 1),
the robot parked on the floor tile (0, 0) (top_down draws it), every map object hidden (duckies and bots on
the road would cover paint), then `top_down(W, H)`.

Pixels <-> metres, computed, not fitted. `_render_img(top_down=True)` uses gluPerspective(fov_y = 75 deg,
W / H) and gluLookAt(eye (a, h, b), target (a, 0, b - 0.01), up +y), (a, b) = half the map size,
h = (max(a, b) + 0.1) / tan(fov_y / 2); the tiles lie in the plane y = 0. `homography()` composes the two
matrices and the viewport into the 3x3 map (x, z) m -> (col, row) (pixel centres at integers, rows flipped
as _render_img flips glReadPixels). It keeps the keystone of the 0.2 degree tilt towards the look-at point
(the north 0.26 % farther away) that an affine mapping such as trajectory_plot.world_to_pixel leaves out
(up to 4 px at the corners of a 4096x3072 render, 2.8 mm on tile edges). 4096x3072 gives 1.40 mm per pixel
on the 7 x 7 vitjax_loop, 1.59 mm on the 8 x 7 vitjax_obstacles. `calibration()` checks the mapping on the
render: every grass edge beside a straight tile lies within 0.25 mm of the tile edge the mapping puts there.

Colours (RGB of the bilinearly resampled render; V = max(R, G, B), Y = (R + G) / 2 - B):
    yellow: Y >= 40 and V >= 100 and R >= G - 15  (dashes Y 80 .. 140; asphalt Y <= 15; grass has G >> R)
    white:  V >= 125 and max - min <= 45 and G <= R + 10 and Y < 40  (the white and the curves' beige tape
            V 170 .. 205, asphalt V 40 .. 75: 125 is the 50 % level of a blurred edge; no grass, no yellow)
A line's middle is the middle of its run of samples, which a symmetric blur leaves where it is whatever the
threshold (the straights' yellow reads 0.0112 for any Y threshold 20 .. 50, and with labelpass's HSV
thresholds); only white_in uses an edge, at the 50 % level.

Straight tiles: 400 profiles across the tile (|t| <= 0.48 tile along it, away from the neighbours'
textures), each 2048 samples of u in (-0.5, 0.5) tile, + = right of the outer driving direction. On each
profile the longest yellow run in |u| < 0.2 (none through dash gaps) and the longest white runs in u > 0.3
and u < -0.3: the white tape runs to the tile edge, so that run ends where the texture ends. Per tile the
median over its profiles, then the median over the tiles (10 + 14).

Curve tiles: rays from the corner the road turns around (Track's: shared by the entry and exit edges) at
1, 2, .., 89 degrees from the entry edge (not 0 and 90: on the bare tile edges the render mixes in the
neighbour's texture), r from 0 to the tile edge in 2048 samples. curve_right's texture is curve_left's
turned, so its ray at phi counts for the table's 90 - phi, as Track._lines reads it ('right_vs_left' in the
notes: the two kinds' smoothed medians differ by < 0.0015 tile). On each ray: yellow = middle of the
longest yellow run in 0.3 < r < 0.8, rays through dash gaps interpolated over the angle per tile (held
constant out to 0 and 90); white_out = middle of the longest white run beyond r = 0.75; white_in = the end
of the white run through r = 0.03 (the corner triangle; its lane-side edge) minus half the 0.078-tile
tape width (TAPE). Median over the tiles (8 + 4) per degree, then a running median over +-3 degrees (the
window clipped to 1 .. 89), read at CURVE_PHI.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings

import cv2
import numpy as np

from nav.closedloop.infractions import CURVE_PHI, Track, right_of

MAPS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                        "sim", "maps")
DEFAULT_MAPS = ("vitjax_loop", "vitjax_obstacles")
DEFAULT_SIZE = (4096, 3072)
FOV_Y_DEG = 75.0  # gym-duckietown's CAMERA_FOV_Y (no domain randomisation)
LOOK_AT_NORTH = 0.01  # m: _render_img's top-down target sits this far north (-z) of the eye
BORDER = 0.1  # m: H_to_fit = max(a, b) + 0.1
TAPE = 0.078  # tiles: tape width, for white_in = lane-side edge - TAPE / 2
SAMPLES = 2048  # per profile / ray
ALONG = 400  # profiles per straight tile
SMOOTH_DEG = 3
NEAR_WHITE_AT = 0.03  # tiles from the corner: inside every curve's corner triangle (its edge >= 0.079)


# ---- pixel mapping --------------------------------------------------------------------------------------
def _look_at(eye, target, up):
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def _perspective(fov_y_deg, aspect, near=0.04, far=100.0):
    f = 1.0 / math.tan(math.radians(fov_y_deg) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2], m[2, 3] = (far + near) / (near - far), 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def homography(grid, tile_size: float, width: int, height: int, fov_y_deg: float = FOV_Y_DEG) -> np.ndarray:
    """3x3 H with (col, row, 1) ~ H @ (x, 0-plane z, 1): world metres -> pixel of the top_down image (pixel k
    covers [k - 0.5, k + 0.5); row 0 at the top)."""
    a, b = grid[0] * tile_size / 2, grid[1] * tile_size / 2
    h = (max(a, b) + BORDER) / math.tan(math.radians(fov_y_deg) / 2)
    clip = _perspective(fov_y_deg, width / float(height)) @ _look_at((a, h, b), (a, 0.0, b - LOOK_AT_NORTH),
                                                                       (0.0, 1.0, 0.0))
    m = clip[[0, 1, 3]][:, [0, 2, 3]]  # (x_clip, y_clip, w_clip) from (x, z, 1): the plane y = 0
    # window: x_w = (ndc_x + 1) W / 2, y_w = (ndc_y + 1) H / 2; col = x_w - 0.5, row = H - y_w - 0.5
    viewport = np.array([[width / 2, 0.0, width / 2 - 0.5],
                         [0.0, -height / 2, height / 2 - 0.5],
                         [0.0, 0.0, 1.0]])
    return viewport @ m


def world_to_pixel(H: np.ndarray, xz: np.ndarray) -> np.ndarray:
    """(..., 2) metres -> (..., 2) float (col, row)."""
    xz = np.asarray(xz, float)
    p = xz @ H[:, :2].T + H[:, 2]
    return p[..., :2] / p[..., 2:]


def sample(image: np.ndarray, H: np.ndarray, xz: np.ndarray) -> np.ndarray:
    """Bilinear RGB (float32) of `image` at the world points xz (rows, n, 2) m."""
    p = world_to_pixel(H, xz).astype(np.float32)
    return cv2.remap(image, p[..., 0], p[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# ---- colours --------------------------------------------------------------------------------------------
def classify(rgb: np.ndarray):
    """(yellow, white) boolean masks of float RGB samples (thresholds: module docstring)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    v = rgb.max(-1)
    chroma = v - rgb.min(-1)
    y = (r + g) / 2 - b
    yellow = (y >= 40) & (v >= 100) & (r >= g - 15)
    white = (v >= 125) & (chroma <= 45) & (g <= r + 10) & (y < 40)
    return yellow, white


def _runs(mask: np.ndarray):
    """[(start, stop)] of the True runs of a 1-d mask (stop exclusive)."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _run(mask, coords, lo, hi, through=None):
    """(first, last) edge (coords units; a sample covers +-half a step) of the longest True run of at least
    3 samples within lo < coords < hi, or of the run covering the sample nearest `through`; None if none."""
    step = coords[1] - coords[0]
    if through is not None:
        k = int(np.argmin(np.abs(coords - through)))
        if not mask[k]:
            return None
        runs = [(s, e) for s, e in _runs(mask) if s <= k < e]
    else:
        runs = [(s, e) for s, e in _runs(mask & (coords > lo) & (coords < hi)) if e - s >= 3]
    if not runs:
        return None
    s, e = max(runs, key=lambda se: se[1] - se[0])
    return float(coords[s] - step / 2), float(coords[e - 1] + step / 2)


def _mid(run):
    return math.nan if run is None else (run[0] + run[1]) / 2


def _width(run):
    return math.nan if run is None else run[1] - run[0]


# ---- rendering ------------------------------------------------------------------------------------------
def render(map_name: str, width: int, height: int):
    """(image (H, W, 3) uint8 RGB, meta) of the map from above, robot parked off the road, objects hidden."""
    from sim.client import SimClient

    with SimClient(map_name, 160, 120) as sim:
        for o in sim.objects():
            sim.set_object(o["index"], visible=False)
        t = sim.meta["tile_size"]
        sim.set_pose(0.1 * t, 0.1 * t, 0.0)  # floor tile (0, 0) in both maps
        img = sim.top_down(width, height)
        meta = sim.meta
    return img, meta


# ---- measuring ------------------------------------------------------------------------------------------
def _straight_tile(image, H, t, cx, cz, d_in):
    """Per-profile (yellow, white_right, white_left) middles (tiles) on one straight tile."""
    c = np.array([cx + 0.5, cz + 0.5])
    along, right = np.array(d_in, float), np.array(right_of(d_in), float)
    u = -0.5 + (np.arange(SAMPLES) + 0.5) / SAMPLES
    s = np.linspace(-0.48, 0.48, ALONG)
    pts = (c + s[:, None, None] * along + u[None, :, None] * right) * t
    yellow, white = classify(sample(image, H, pts))
    rows, widths = [], []
    for k in range(ALONG):
        runs = _run(yellow[k], u, -0.2, 0.2), _run(white[k], u, 0.3, 0.5), _run(white[k], u, -0.5, -0.3)
        rows.append([_mid(r) for r in runs])
        widths.append([_width(r) for r in runs])
    return np.array(rows), np.array(widths)


def _curve_tile(image, H, t, cx, cz, d_in, d_out, turn):
    """((91, 3) (yellow, white_out, white_in) radii (tiles), (91,) yellow run lengths) at the table's angles
    0, 1, .., 90 degrees on one curve tile (NaN at 0 and 90, and for yellow in dash gaps)."""
    c = np.array([cx + 0.5, cz + 0.5])
    d_in, d_out = np.array(d_in, float), np.array(d_out, float)
    o = c - 0.5 * d_in + 0.5 * d_out
    deg = np.arange(1, 90, dtype=float)  # not 0 and 90: the bare tile edges mix in the neighbour's texture
    table_deg = deg if turn == "left" else 90.0 - deg
    phi = np.radians(deg)
    rays = np.cos(phi)[:, None] * -d_out + np.sin(phi)[:, None] * d_in  # (89, 2)
    rmax = 1.0 / np.maximum(np.cos(phi), np.sin(phi))
    frac = (np.arange(SAMPLES) + 0.5) / SAMPLES
    r = frac[None, :] * rmax[:, None]  # (89, S)
    pts = (o + r[..., None] * rays[:, None, :]) * t
    yellow, white = classify(sample(image, H, pts))
    out = np.full((91, 3), np.nan)
    widths = np.full(91, np.nan)
    for k in range(len(deg)):
        rk = r[k]
        yel = _run(yellow[k], rk, 0.3, 0.8)
        near = _run(white[k], rk, 0.0, 0.3, through=NEAR_WHITE_AT)
        out[int(round(table_deg[k]))] = (_mid(yel), _mid(_run(white[k], rk, 0.75, rmax[k] + 1)),
                                         math.nan if near is None else near[1] - TAPE / 2)
        widths[int(round(table_deg[k]))] = _width(yel)
    return out, widths


def calibration(image, H, track: Track) -> tuple[float, float]:
    """(median, max abs) offset (mm, + = outward) of the grass edges beside the straight tiles from the tile
    edges the mapping puts there (the 50 % level of the green excess G - (R + B) / 2 across each edge, median
    along it); NaNs if no straight tile borders grass."""
    t = track.tile_size
    u = 0.5 + (np.arange(-200, 200) + 0.5) / 2048  # across the tile edge, tiles from the axis
    offs = []
    for cx, cz, turn in track.tiles:
        if turn != "straight":
            continue
        _, _, d_in, _ = track.cells[(cx, cz)]
        c = np.array([cx + 0.5, cz + 0.5])
        right = np.array(right_of(d_in), float)
        for side in (1, -1):
            n = (cx + side * right[0], cz + side * right[1])
            if (int(n[0]), int(n[1])) in track.cells:
                continue
            s = np.linspace(-0.45, 0.45, 100)
            pts = (c + s[:, None, None] * np.array(d_in, float) + side * u[None, :, None] * right) * t
            rgb = sample(image, H, pts)
            # grass: G above the mean of R and B; tape / road: not. 50 % level of the green excess.
            green = rgb[..., 1] - (rgb[..., 0] + rgb[..., 2]) / 2
            prof = np.median(green, axis=0)
            lo, hi = np.median(prof[:150]), np.median(prof[-150:])
            k = int(np.argmax(prof >= (lo + hi) / 2))
            if hi - lo < 10 or k == 0:
                continue  # no grass edge there
            f = ((lo + hi) / 2 - prof[k - 1]) / (prof[k] - prof[k - 1])
            edge = u[k - 1] + f * (u[k] - u[k - 1])
            offs.append((edge - 0.5) * t * 1000)
    if not offs:
        return math.nan, math.nan
    return float(np.median(offs)), float(np.max(np.abs(offs)))


def measure_map(map_name: str, size=DEFAULT_SIZE, image=None) -> dict:
    """Raw per-tile measurements of one map: {'straight': (n, 3), 'curve': (m, 91, 3), 'mm_per_px', ...}."""
    path = os.path.join(MAPS_DIR, map_name + ".yaml")
    track = Track.from_map(path)
    w, h = size
    if image is None:
        image, _ = render(map_name, w, h)
    img = np.ascontiguousarray(image.astype(np.float32))
    t = track.tile_size
    H = homography(track.grid, t, w, h)
    straight, curve = [], []
    for cx, cz, turn in track.tiles:
        _, _, d_in, d_out = track.cells[(cx, cz)]
        if turn == "straight":
            straight.append(_straight_tile(img, H, t, cx, cz, d_in))
        else:
            curve.append(_curve_tile(img, H, t, cx, cz, d_in, d_out, turn))
    a, b = track.grid[0] * t / 2, track.grid[1] * t / 2
    px = world_to_pixel(H, np.array([[a - 0.5, b], [a + 0.5, b]]))  # scale at the map centre
    return {"straight": np.array([m for m, _ in straight]), "straight_width": np.array([w for _, w in straight]),
            "curve": np.array([m for m, _ in curve]), "curve_yellow_width": np.array([w for _, w in curve]),
            "curve_turns": [turn for _, _, turn in track.tiles if turn != "straight"],
            "mm_per_px": 1000.0 / float(np.linalg.norm(px[1] - px[0])),
            "calibration_mm": calibration(img, H, track)}


def _fill_gaps(v: np.ndarray) -> np.ndarray:
    ok = np.isfinite(v)
    if ok.sum() < 2:
        return v
    x = np.arange(len(v))
    return np.interp(x, x[ok], v[ok])


def _smooth(v: np.ndarray, half: int = SMOOTH_DEG) -> np.ndarray:
    """Running median over +-half degrees (the window clipped at 0 and 90)."""
    return np.array([np.nanmedian(v[max(0, k - half):k + half + 1]) for k in range(len(v))])


def combine(raw: list[dict]) -> dict:
    """The table from measure_map results: per-tile medians, medians over the tiles, curve rays smoothed and
    read at CURVE_PHI; plus notes (spread over tiles, tape widths, mm per pixel, calibration)."""
    names_s, names_c = ("yellow", "white_right", "white_left"), ("yellow", "white_out", "white_in")
    st = np.concatenate([np.nanmedian(m["straight"], axis=1) for m in raw])  # (tiles, 3)
    cu = np.concatenate([m["curve"] for m in raw]).copy()  # (tiles, 91, 3)
    for k in range(len(cu)):
        cu[k, :, 0] = _fill_gaps(cu[k, :, 0])  # yellow across dash gaps (and out to 0 and 90)
    with warnings.catch_warnings():  # rays 0 and 90 are NaN on every tile
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(cu, axis=0)  # (91, 3)
        turns = np.concatenate([m["curve_turns"] for m in raw])
        # curve_right read at 90 - angle against curve_left, both smoothed: the same paint (one table)
        lr = np.full_like(med, np.nan)
        if {"left", "right"} <= set(turns):
            for i in range(3):
                lr[:, i] = (_smooth(np.nanmedian(cu[turns == "right", :, i], axis=0))
                            - _smooth(np.nanmedian(cu[turns == "left", :, i], axis=0)))
    idx = CURVE_PHI.astype(int)
    curve = {name: np.round(_smooth(med[:, i])[idx], 4) for i, name in enumerate(names_c)}
    straight = {name: round(float(np.median(st[:, i])), 4) for i, name in enumerate(names_s)}
    spread = {name: round(float(st[:, i].max() - st[:, i].min()), 4) for i, name in enumerate(names_s)}
    sw = np.concatenate([np.nanmedian(m["straight_width"], axis=1) for m in raw])
    return {"straight": straight, "curve": curve, "curve_phi": CURVE_PHI.copy(),
            "tiles": {"straight": len(st), "curve": len(cu)}, "straight_spread": spread,
            "straight_widths": {name: round(float(np.median(sw[:, i])), 4) for i, name in enumerate(names_s)},
            "curve_raw": {name: np.round(med[:, i], 4) for i, name in enumerate(names_c)},
            "right_vs_left": {name: round(float(np.nanmax(np.abs(lr[:, i]))), 4) if np.isfinite(lr[:, i]).any()
                              else math.nan for i, name in enumerate(names_c)},
            "mm_per_px": [round(m["mm_per_px"], 3) for m in raw],
            "calibration_mm": [[round(v, 2) for v in m["calibration_mm"]] for m in raw]}


def measure(maps=DEFAULT_MAPS, size=DEFAULT_SIZE) -> dict:
    """Render every map at `size` (W, H) and measure the painted-line table (see the module docstring)."""
    return combine([measure_map(m, size) for m in maps])


def format_table(table: dict) -> str:
    """The table as the constants of infractions.py read (3 decimals)."""
    s = table["straight"]
    lines = ["STRAIGHT_LINES = {" + ", ".join(f'"{k}": {s[k]:.3f}' for k in ("yellow", "white_right",
                                                                            "white_left")) + "}",
             "CURVE_PHI = np.arange(0.0, 91.0, 5.0)", "CURVE_LINES = {"]
    for name in ("yellow", "white_out", "white_in"):
        v = [f"{x:.3f}" for x in table["curve"][name]]
        head = f'    "{name}": np.array(['
        lines.append(head + ", ".join(v[:10]) + ",")
        lines.append(" " * len(head) + ", ".join(v[10:]) + "]),")
    lines.append("}")
    return "\n".join(lines)


def to_json(table: dict) -> dict:
    return {k: ({kk: (vv.tolist() if isinstance(vv, np.ndarray) else vv) for kk, vv in v.items()}
                if isinstance(v, dict) else (v.tolist() if isinstance(v, np.ndarray) else v))
            for k, v in table.items()}


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad size {text!r}: want WxH, e.g. 4096x3072") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"bad size {text!r}: each side 16..4096")
    return w, h


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nav.closedloop.painted_lines",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS))
    ap.add_argument("--size", type=_size, default=DEFAULT_SIZE, help="top-down render WxH (default 4096x3072)")
    ap.add_argument("--json", help="also write the table (and per-map notes) to this JSON file")
    args = ap.parse_args(argv)
    from nav.closedloop.infractions import MapError
    from sim.client import SimError, available

    if not available():
        print("painted_lines: simulator venv missing: run `bash sim/setup.sh`", file=sys.stderr)
        return 2
    t0 = time.time()
    try:
        table = measure(args.maps, args.size)
    except (SimError, MapError) as e:
        print(f"painted_lines: {e}", file=sys.stderr)
        return 1
    print(format_table(table))
    print(f"# {table['tiles']['straight']} straight, {table['tiles']['curve']} curve tiles of "
          f"{' '.join(args.maps)} at {args.size[0]}x{args.size[1]} ({', '.join(map(str, table['mm_per_px']))} "
          f"mm/px), {time.time() - t0:.0f} s; straights' spread over tiles {table['straight_spread']}, run "
          f"widths {table['straight_widths']}; curve_right vs curve_left {table['right_vs_left']}; grass edges "
          f"vs mapped tile edges (median, max abs) {table['calibration_mm']} mm")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(to_json(table), maps=list(args.maps), size=list(args.size)), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
