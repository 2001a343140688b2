"""Top-down trajectory plot: the robot's path over the simulator's whole-map render, with infraction markers.

    from nav.trajectory_plot import draw, save
    image = draw(sim.top_down(), grid=(7, 7), tile_size=0.585, runs=result["runs"])   # (600, 800, 3) RGB
    save("runs/eval.png", image)

Written by `python -m nav.evaluate ... --plot out.png`. Colours: outer loop blue, inner loop orange
(one polyline per direction, broken at recoveries), minor infractions yellow circles, major red crosses
(with a short reason label), recovery poses green dots.

World -> pixel: gym-duckietown renders top_down from straight above the map centre (a, b) = half the map
size, at a height chosen so that max(a, b) + 0.1 m fills half the image height; the image's up is -z
(north) and right is +x (east). So pixels per metre = (H / 2) / (max(a, b) + 0.1), centred at (W/2, H/2).
"""
from __future__ import annotations

import cv2
import numpy as np

COLOURS = {"outer": (40, 110, 255), "inner": (255, 140, 0)}  # RGB
MINOR, MAJOR, RECOVERY = (255, 230, 0), (230, 0, 0), (0, 200, 60)


def world_to_pixel(xz, grid, tile_size: float, shape) -> np.ndarray:
    """(n, 2) world (x, z) in metres -> (n, 2) float (col, row) pixels of a top_down image of `shape`."""
    h, w = shape[:2]
    a, b = grid[0] * tile_size / 2, grid[1] * tile_size / 2
    ppm = (h / 2) / (max(a, b) + 0.1)
    xz = np.asarray(xz, float).reshape(-1, 2)
    return np.stack([w / 2 + (xz[:, 0] - a) * ppm, h / 2 + (xz[:, 1] - b) * ppm], axis=1)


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


def save(path: str, image: np.ndarray) -> None:
    """Write an RGB image as PNG; OSError (one line) when it cannot be written."""
    if not cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1])):
        raise OSError(f"cannot write {path}")
