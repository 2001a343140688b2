"""The painted-line table of nav/closedloop/infractions.py (STRAIGHT_LINES, CURVE_LINES) regenerated from the
simulator's top-down render by nav/closedloop/painted_lines.py, and that measurement checked on a synthetic
render painted from the table itself (no simulator needed for that part).

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_painted_lines.py
The simulator part renders both maps at 2048x1536 (2.8 / 3.2 mm per pixel; the module takes 30 - 45 s on
2 cores): there the table comes out within 0.002 tile of the 4096x3072 measurement infractions.py states.
It skips, saying why, without the simulator venv.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from nav.closedloop import infractions as inf
from nav.closedloop import painted_lines as pl
from nav.closedloop import trajectory_plot

MAPS = ("vitjax_loop", "vitjax_obstacles")
SIZE = (2048, 1536)
T = 0.585
# Tolerances (tiles) the committed constants hold to against the render. Measured max |committed - render|
# at 2048x1536: straights yellow 0.0018 (1.1 mm), whites 0.0009; curves yellow 0.0034, white_out 0.0012,
# white_in 0.0033 but 0.010 at 0 degrees (test_curve_white_in_at_the_entry_edge). At 4096x3072 the same
# within 0.0003, but 0.011 at 0 degrees.
STRAIGHT_TOL = 0.0034  # 2 mm
CURVE_TOL = 0.005


# ---- no simulator: the pixel mapping and the measurement on a synthetic render ---------------------------
def test_homography_is_the_top_down_camera():
    w, h = 4096, 3072
    for grid in ((7, 7), (8, 7)):
        H = pl.homography(grid, T, w, h)
        a, b = grid[0] * T / 2, grid[1] * T / 2
        # the look-at point (1 cm north of the map centre) is the image centre
        assert pl.world_to_pixel(H, [a, b - 0.01]) == pytest.approx([w / 2 - 0.5, h / 2 - 0.5], abs=1e-6)
        # east = +col, south = +row, at (H/2) / (max(a, b) + 0.1) pixels per metre there
        ppm = (h / 2) / (max(a, b) + 0.1)
        d = pl.world_to_pixel(H, [[a + 0.01, b - 0.01], [a, b]]) - [w / 2 - 0.5, h / 2 - 0.5]
        assert d[0] == pytest.approx([0.01 * ppm, 0.0], abs=0.01)
        assert d[1] == pytest.approx([0.0, 0.01 * ppm], abs=0.01)
        # trajectory_plot's affine mapping agrees to a few pixels over the whole map: it leaves out the
        # keystone of the 0.2 degree tilt towards the look-at point (the north is 0.26 % farther away)
        corners = np.array([[0, 0], [2 * a, 0], [0, 2 * b], [2 * a, 2 * b]], float)
        gap = pl.world_to_pixel(H, corners) - trajectory_plot.world_to_pixel(corners, grid, T, (h, w))
        assert 1.0 < np.abs(gap).max() < 5.0
        assert gap[0, 1] > 0 and gap[0, 0] > 0 > gap[1, 0]  # north corners: nearer the image centre


def _paint(track: inf.Track, size, supersample: int = 2) -> np.ndarray:
    """A top-down 'render' of `track` whose lines lie exactly where infractions.py's table puts them:
    straight lines (yellow 0.045, whites 0.070 tile wide, inside the tile), curve lines at the CURVE_LINES
    radii read as Track._lines reads them (curve_right at 90 - angle), the near white a corner region up to
    white_in + TAPE / 2. Grass off the road. Anti-aliased by supersampling."""
    w, h = size
    t = track.tile_size
    H = pl.homography(track.grid, t, w, h)
    Hinv = np.linalg.inv(H)
    colours = {"grass": (75, 100, 40), "road": (60, 60, 58), "yellow": (195, 190, 110), "white": (190, 190, 190)}
    out = np.zeros((h, w, 3))
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    for dy in offsets:
        for dx in offsets:
            img = np.empty((h, w, 3))
            img[:] = colours["grass"]
            for (ci, cj), (_, turn, d_in, d_out) in track.cells.items():
                box = pl.world_to_pixel(H, np.array([[ci, cj], [ci + 1, cj + 1]], float) * t)
                c0, r0 = np.floor(box[0]).astype(int) - 2
                c1, r1 = np.ceil(box[1]).astype(int) + 3
                cols, rows = np.meshgrid(np.arange(c0, c1, dtype=float), np.arange(r0, r1, dtype=float))
                q = np.stack([cols + dx, rows + dy, np.ones_like(cols)], -1) @ Hinv.T
                p = q[..., :2] / q[..., 2:] / t  # tiles
                m = (np.floor(p[..., 0]) == ci) & (np.floor(p[..., 1]) == cj)
                v = p[m]
                c = np.array([ci + 0.5, cj + 0.5])
                paint = np.empty((len(v), 3))
                paint[:] = colours["road"]
                if turn == "straight":
                    u = (v - c) @ np.array(inf.right_of(d_in), float)
                    yellow = np.abs(u - inf.STRAIGHT_LINES["yellow"]) < 0.0225
                    white = ((np.abs(u - inf.STRAIGHT_LINES["white_right"]) < 0.035)
                             | (np.abs(u - inf.STRAIGHT_LINES["white_left"]) < 0.035))
                else:
                    o = c - 0.5 * np.array(d_in) + 0.5 * np.array(d_out)
                    rel = v - o
                    phi = np.degrees(np.arctan2(np.abs(rel @ np.array(d_in)), np.abs(rel @ np.array(d_out))))
                    phi = phi if turn == "left" else 90.0 - phi
                    r = np.hypot(rel[:, 0], rel[:, 1])
                    ry, ro, ri = (np.interp(phi, inf.CURVE_PHI, inf.CURVE_LINES[n])
                                  for n in ("yellow", "white_out", "white_in"))
                    yellow = np.abs(r - ry) < 0.0225
                    white = (np.abs(r - ro) < 0.035) | (r < ri + pl.TAPE / 2)
                paint[yellow] = colours["yellow"]
                paint[white] = colours["white"]
                sub = img[r0:r1, c0:c1]
                sub[m] = paint
            out += img
    return (out / supersample**2).round().astype(np.uint8)


def test_measurement_recovers_a_painted_table():
    """End to end without the simulator: conventions (+ = right of the outer direction, curve angles from the
    entry edge, curve_right read at 90 - angle, white_in = edge - TAPE / 2) as infractions.py reads them."""
    track = inf.Track.from_map("sim/maps/vitjax_loop.yaml")  # straights, left and right curves
    image = _paint(track, SIZE)
    table = pl.combine([pl.measure_map("vitjax_loop", SIZE, image=image)])
    for name, value in inf.STRAIGHT_LINES.items():
        assert table["straight"][name] == pytest.approx(value, abs=0.001), name
    deg = np.arange(0.0, 91.0)
    for name, values in inf.CURVE_LINES.items():
        model = np.interp(deg, inf.CURVE_PHI, values)
        model[[0, 90]] = np.nan  # not measured: the bare tile edges
        expected = pl._smooth(model)[inf.CURVE_PHI.astype(int)]  # the +-3 degree running median
        np.testing.assert_allclose(table["curve"][name], expected, atol=0.0015, err_msg=name)
    assert max(np.abs(table["calibration_mm"][0])) < 0.3 * table["mm_per_px"][0]  # grass edges = tile edges


# ---- the simulator: the committed constants against the render ----------------------------------------------
@pytest.fixture(scope="module")
def measured():
    from sim import client as simclient

    if not simclient.available():
        pytest.skip("simulator venv missing: run `bash sim/setup.sh`")
    return pl.measure(MAPS, SIZE)


def test_render_is_mapped_to_the_tile_grid(measured):
    # every grass edge beside a straight tile lies where the computed pixel mapping puts the tile edge
    # (measured: within 0.25 mm at 4096x3072, 0.5 mm at 2048x1536; an affine mapping is 2.8 mm off)
    assert measured["tiles"] == {"straight": 24, "curve": 12}
    for (median, worst), mm_per_px in zip(measured["calibration_mm"], measured["mm_per_px"]):
        assert abs(median) < 0.1 * mm_per_px and worst < 0.3 * mm_per_px


def test_straight_lines_match_the_render(measured):
    for name, value in inf.STRAIGHT_LINES.items():
        assert measured["straight"][name] == pytest.approx(value, abs=STRAIGHT_TOL), name
        assert measured["straight_spread"][name] < 0.002, name  # every straight tile has the same paint


def test_curve_lines_match_the_render(measured):
    for name, values in inf.CURVE_LINES.items():
        got = np.asarray(measured["curve"][name])
        check = np.ones(len(values), bool)
        if name == "white_in":
            check[0] = False  # test_curve_white_in_at_the_entry_edge_is_the_one_known_difference
        diff = np.abs(got - values)[check]
        assert diff.max() <= CURVE_TOL, (name, np.round(got, 3).tolist())


def test_curve_white_in_at_the_entry_edge_is_the_one_known_difference(measured):
    """The committed near white at 0 degrees (0.060) is 0.011 tile inside what the render gives there (0.070-0.071;
    0.066 at 5 degrees): the corner triangle is widest at the entry edge, and a ray on the bare tile edge mixes in
    the neighbouring tile. Kept as committed, since the harness's published rows were charged with it; this pins
    the difference so that a change on either side shows."""
    gap = measured["curve"]["white_in"][0] - inf.CURVE_LINES["white_in"][0]
    assert gap == pytest.approx(0.011, abs=0.003)


def test_curve_right_is_curve_left_turned(measured):
    """What lets one table serve both curves (infractions.py): curve_right's paint read at 90 degrees minus
    the angle is curve_left's (2 curve_right, 10 curve_left tiles; smoothed medians)."""
    for name, gap in measured["right_vs_left"].items():
        assert gap < 0.003, name
    assert all(math.isfinite(v) for v in measured["curve"]["yellow"])  # filled across the dash gaps
