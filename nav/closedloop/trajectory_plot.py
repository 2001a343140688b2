"""Top-down trajectory plot: the robot's path over the simulator's whole-map render, with infraction markers.

    from nav.closedloop.trajectory_plot import draw, save
    image = draw(sim.top_down(), grid=(7, 7), tile_size=0.585, runs=result["runs"])   # (600, 800, 3) RGB
    save("runs/eval.png", image)

    zoom = close_up(sim.top_down(4096, 3072), (7, 7), 0.585, centre=(x, z), track=track,
                    poses=[(x, z, angle, (255, 40, 40))])       # a flagged moment: body, painted lines

Written by `python -m nav.evaluate ... --plot out.png`. Colours: outer loop blue, inner loop orange
(one polyline per direction, broken at recoveries), minor infractions yellow circles, major red crosses
(with a short reason label), recovery poses green dots.

World -> pixel: gym-duckietown renders top_down from above the map centre (a, b) = half the map size,
looking at (a, b - 0.01) (its gluLookAt target sits 1 cm north of the eye), at a height chosen so that
max(a, b) + 0.1 m fills half the image height; the image's up is -z (north) and right is +x (east). So
pixels per metre = (H / 2) / (max(a, b) + 0.1), and the image centre (W/2, H/2) shows (a, b - 0.01): the
render's lines sit 1 cm south of a mapping centred on (a, b) (measured on a 3200x2400 render: rows of
straight tiles 1.0 cm off, columns 0.0).
"""
from __future__ import annotations

import cv2
import numpy as np

from vitjax.atomic_dir import atomic_file

COLOURS = {"outer": (40, 110, 255), "inner": (255, 140, 0)}  # RGB
MINOR, MAJOR, RECOVERY = (255, 230, 0), (230, 0, 0), (0, 200, 60)
LOOK_AT_NORTH = 0.01  # m: the top-down camera looks at the map centre moved this far north (-z)


def world_to_pixel(xz, grid, tile_size: float, shape) -> np.ndarray:
    """(n, 2) world (x, z) in metres -> (n, 2) float (col, row) pixels of a top_down image of `shape`."""
    h, w = shape[:2]
    a, b = grid[0] * tile_size / 2, grid[1] * tile_size / 2
    ppm = (h / 2) / (max(a, b) + 0.1)
    xz = np.asarray(xz, float).reshape(-1, 2)
    # - 0.5: pixel k spans [k, k + 1) of the image plane, and cv2 / indexing address its centre as k
    return np.stack([w / 2 - 0.5 + (xz[:, 0] - a) * ppm,
                     h / 2 - 0.5 + (xz[:, 1] - (b - LOOK_AT_NORTH)) * ppm], axis=1)


def draw(top_down: np.ndarray, grid, tile_size: float, runs: list[dict]) -> np.ndarray:
    """top_down (H, W, 3) uint8 RGB; runs: [{'direction': 'outer'|'inner', 'trajectory': [[x, z], ...]
    (or [x, z, angle]) with None between pieces, 'events': [{'kind': 'minor'|'major', 'x', 'z', 'reason',
    'recovered_to'}]}]
    -> a new (H, W, 3) uint8 RGB image."""
    img = np.ascontiguousarray(top_down.copy())
    shape = img.shape

    def px(points):
        return np.rint(world_to_pixel(points, grid, tile_size, shape)).astype(np.int32)

    for run in runs:
        colour = COLOURS.get(run.get("direction"), (255, 255, 255))
        piece = []
        for p in list(run.get("trajectory", [])) + [None]:
            if p is None:
                if len(piece) > 1:
                    cv2.polylines(img, [px(piece).reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
                piece = []
            else:
                piece.append(p[:2])  # [x, z] or [x, z, angle]
    for run in runs:
        for e in run.get("events", []):
            if e.get("cancelled"):
                continue
            c, r = px([[e["x"], e["z"]]])[0]
            if e["kind"] == "minor":
                cv2.circle(img, (int(c), int(r)), 5, MINOR, 2, cv2.LINE_AA)
            else:
                cv2.drawMarker(img, (int(c), int(r)), MAJOR, cv2.MARKER_TILTED_CROSS, 12, 2)
                cv2.putText(img, e.get("reason", ""), (int(c) + 6, int(r) - 6), cv2.FONT_HERSHEY_SIMPLEX,
                            0.35, MAJOR, 1, cv2.LINE_AA)
                if e.get("recovered_to"):
                    rc, rr = px([e["recovered_to"][:2]])[0]
                    cv2.circle(img, (int(rc), int(rr)), 3, RECOVERY, -1)
    return img


LINE_COLOURS = {"yellow": (255, 0, 255), "white_right": (0, 255, 255), "white_left": (0, 255, 255)}
CENTRE, FOOTPRINT = (0, 230, 80), (255, 40, 40)


def close_up(top_down: np.ndarray, grid, tile_size: float, centre, half_size: float = 0.35, track=None,
             lines: dict | None = None, poses=(), marks=(), text=(), out_px: int = 800) -> np.ndarray:
    """A zoomed top-down view of the square `centre` (x, z) +- half_size m, upscaled to out_px.

    track: nav.closedloop.infractions.Track: draws its modelled painted-line middles (magenta on the yellow, cyan on
    the whites) and both painted lane centres (green). lines: {label: ((n, 2) points m, RGB)} polylines
    (a trajectory, another reference). poses: [(x, z, angle, RGB)]: the robot body (infractions.footprint)
    with its axle point. marks: [(x, z, RGB)] small rings. text: lines of caption. -> (out_px, out_px, 3)."""
    from nav.closedloop import infractions as inf

    (c0, r0), (c1, r1) = world_to_pixel([[centre[0] - half_size, centre[1] - half_size],
                                         [centre[0] + half_size, centre[1] + half_size]], grid, tile_size,
                                        top_down.shape)
    c0, r0 = max(0, int(np.floor(c0))), max(0, int(np.floor(r0)))
    c1, r1 = min(top_down.shape[1], int(np.ceil(c1))), min(top_down.shape[0], int(np.ceil(r1)))
    zoom = out_px / max(c1 - c0, r1 - r0)
    img = cv2.resize(np.ascontiguousarray(top_down[r0:r1, c0:c1]), None, fx=zoom, fy=zoom,
                     interpolation=cv2.INTER_CUBIC)
    shift = 4  # cv2 sub-pixel drawing: coordinates in 1/16 px

    def px(points):
        p = (world_to_pixel(points, grid, tile_size, top_down.shape) - [c0, r0] + 0.5) * zoom - 0.5
        return np.rint(p * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)

    def poly(points, colour, closed=False, width=1):
        cv2.polylines(img, [px(points)], closed, colour, width, cv2.LINE_AA, shift)

    if track is not None:
        for name, pieces in track.painted_lines().items():
            for piece in pieces:
                poly(piece, LINE_COLOURS[name])
        for d in (+1, -1):
            pts = track.centre_line(d)["points"]
            poly(np.vstack([pts, pts[:1]]), CENTRE)
    for label, (points, colour) in (lines or {}).items():
        if len(points) > 1:
            poly(np.asarray(points, float)[:, :2], colour, width=2)
    for x, z, angle, colour in poses:
        poly(inf.footprint(x, z, angle)[[0, 1, 3, 2]], colour, closed=True, width=2)
        cv2.circle(img, tuple(px([[x, z]])[0, 0]), 3 << shift, colour, -1, cv2.LINE_AA, shift)
    for x, z, colour in marks:
        cv2.circle(img, tuple(px([[x, z]])[0, 0]), 7 << shift, colour, 2, cv2.LINE_AA, shift)
    text = [line for line in text if line]
    if text:  # a dark band behind the caption so that it reads over lines and grass
        band = img[:12 + 18 * len(text)]
        band[:] = (band * 0.35).astype(np.uint8)
    for k, line in enumerate(text):
        cv2.putText(img, line, (8, 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img


def png_only(path) -> str | None:
    """An existing --plot is replaced only when it is a PNG (an earlier plot), never another file."""
    with open(path, "rb") as f:
        return None if f.read(8) == b"\x89PNG\r\n\x1a\n" else "is not a PNG image"


def save(path: str, image: np.ndarray, inputs=()) -> None:
    """Write an RGB image as PNG, whole (atomic_file: a temporary sibling renamed over `path`); OSError (one
    line) when it cannot be encoded, OutputRefused when `path` is a file that is not a PNG."""
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise OSError(f"cannot write {path}")
    with atomic_file(path, overwrite=True, owner=png_only, inputs=inputs, flag="--plot") as tmp:
        tmp.write_bytes(png.tobytes())
