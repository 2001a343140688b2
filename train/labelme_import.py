"""Read labelme JSON annotations into (image, class map) pairs, as labelme2voc rasterises them.

Shapes are drawn in file order, later shapes over earlier ones: polygon, rectangle, circle (centre and a
point on the rim), line/linestrip (10 px wide) and point (radius 5). Label names must be the project's classes
or `__ignore__` (id -1); anything else is refused before any file is written, naming each unknown label.
The image comes from the embedded `imageData` when present, else from `imagePath` beside the JSON file.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np

from vitjax.classes import CLASS_ID, IGNORE_ID, IGNORE_NAME

LINE_WIDTH = 10
POINT_RADIUS = 5


class LabelmeError(ValueError):
    """An annotation that cannot be imported. One line."""


def label_id(name: str) -> int | None:
    return IGNORE_ID if name == IGNORE_NAME else CLASS_ID.get(name)


def _read_image(doc: dict, json_path: Path) -> np.ndarray:
    if doc.get("imageData"):
        data = np.frombuffer(base64.b64decode(doc["imageData"]), np.uint8)
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
        source = "embedded imageData"
    else:
        image_path = json_path.parent / str(doc.get("imagePath", ""))
        bgr = cv2.imread(str(image_path), cv2.IMREAD_COLOR) if image_path.is_file() else None
        source = str(image_path)
    if bgr is None:
        raise LabelmeError(f"{json_path.name}: cannot decode the image ({source})")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _draw(label: np.ndarray, shape: dict, value: int, where: str) -> None:
    kind = shape.get("shape_type") or "polygon"
    pts = np.asarray(shape.get("points", []), np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise LabelmeError(f"{where}: shape without points")
    ipts = np.round(pts).astype(np.int32)
    if kind == "polygon":
        cv2.fillPoly(label, [ipts], value)
    elif kind == "rectangle" and len(ipts) == 2:
        cv2.rectangle(label, tuple(ipts[0]), tuple(ipts[1]), value, -1)
    elif kind == "circle" and len(pts) == 2:
        radius = int(round(np.linalg.norm(pts[1] - pts[0])))
        cv2.circle(label, tuple(ipts[0]), radius, value, -1)
    elif kind in ("line", "linestrip"):
        cv2.polylines(label, [ipts], False, value, LINE_WIDTH)
    elif kind == "point":
        cv2.circle(label, tuple(ipts[0]), POINT_RADIUS, value, -1)
    else:
        raise LabelmeError(f"{where}: unsupported shape_type {kind!r} with {len(pts)} points")


def read_annotation(json_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 (H, W, 3), label int32 (H, W)) for one labelme JSON file; background where unlabelled."""
    try:
        doc = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LabelmeError(f"{json_path.name}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("shapes"), list):
        raise LabelmeError(f"{json_path.name}: not a labelme file (no 'shapes' list)")
    rgb = _read_image(doc, json_path)
    label = np.zeros(rgb.shape[:2], np.int32)
    for k, shape in enumerate(doc["shapes"]):
        _draw(label, shape, label_id(shape.get("label", "")), f"{json_path.name} shape {k}")
    return rgb, label


def unknown_labels(json_paths) -> dict[str, list[str]]:
    """{unknown label: [files]} over all files (checked before anything is written)."""
    unknown: dict[str, list[str]] = {}
    for path in json_paths:
        try:
            shapes = json.loads(path.read_text()).get("shapes", [])
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            continue  # reported by read_annotation
        for shape in shapes:
            name = shape.get("label", "") if isinstance(shape, dict) else ""
            if label_id(name) is None:
                unknown.setdefault(name, [])
                if path.name not in unknown[name]:
                    unknown[name].append(path.name)
    return unknown


def find_annotations(in_dir: Path) -> list[Path]:
    if not in_dir.is_dir():
        raise LabelmeError(f"--in {in_dir} is not a directory")
    paths = sorted(in_dir.glob("*.json"))
    if not paths:
        raise LabelmeError(f"no labelme .json files in {in_dir}")
    bad = unknown_labels(paths)
    if bad:
        listing = "; ".join(f"{name!r} in {', '.join(files[:3])}" for name, files in sorted(bad.items()))
        raise LabelmeError(f"unknown label names (not in the project's classes): {listing}")
    return paths
