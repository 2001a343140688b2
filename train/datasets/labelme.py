"""Read labelme JSON annotations into (image, class map) pairs, as labelme2voc rasterises them.

Shapes are drawn in file order, later shapes over earlier ones: polygon, rectangle, circle (centre and a
point on the rim), line/linestrip (10 px wide) and point (radius 5). Label names must be the project's classes
or `__ignore__` (id -1); anything else is refused before any file is written, naming each unknown label.
Every shape is checked first, in every file: an object with a string `label`, and `points` a non-empty list
of [x, y] pairs of finite numbers; a malformed one is refused naming the file and the shape's index.
The image comes from the embedded `imageData` when present, else from `imagePath` beside the JSON file.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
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
        try:
            data = np.frombuffer(base64.b64decode(doc["imageData"]), np.uint8)
        except (binascii.Error, TypeError, ValueError):  # not base64, or not even a string
            raise LabelmeError(f"{json_path.name}: imageData is not base64 image data") from None
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        source = "embedded imageData"
    else:
        image_path = json_path.parent / str(doc.get("imagePath", ""))
        bgr = cv2.imread(str(image_path), cv2.IMREAD_COLOR) if image_path.is_file() else None
        source = str(image_path)
    if bgr is None:
        raise LabelmeError(f"{json_path.name}: cannot decode the image ({source})")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _show(value, limit: int = 60) -> str:
    """A JSON value as the file spells it, cut to one short line."""
    text = json.dumps(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_shape(shape, where: str) -> tuple[str, str, np.ndarray]:
    """(label, shape_type, points (N, 2) float64) of one labelme shape; LabelmeError naming `where` otherwise."""
    if not isinstance(shape, dict):
        raise LabelmeError(f"{where} is {_show(shape)}, not an object with a label and points")
    if "label" not in shape:
        raise LabelmeError(f"{where} has no label")
    label = shape["label"]
    if not isinstance(label, str):
        raise LabelmeError(f"{where}: label must be a string, got {_show(label)}")
    kind = shape.get("shape_type") or "polygon"
    if not isinstance(kind, str):
        raise LabelmeError(f"{where}: shape_type must be a string, got {_show(kind)}")
    if "points" not in shape:
        raise LabelmeError(f"{where} has no points")
    pts = shape["points"]
    if not (isinstance(pts, list) and pts
            and all(isinstance(p, list) and len(p) == 2 and all(map(_is_number, p)) for p in pts)):
        raise LabelmeError(f"{where}: points must be a non-empty list of [x, y] number pairs, got {_show(pts)}")
    return label, kind, np.asarray(pts, np.float64)


def _draw(label: np.ndarray, kind: str, pts: np.ndarray, value: int, where: str) -> None:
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


def load_shapes(json_path: Path) -> tuple[dict, list[tuple[str, str, np.ndarray]]]:
    """(document, checked shapes) of one labelme JSON file; LabelmeError naming the file (and shape) otherwise."""
    try:
        doc = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LabelmeError(f"{json_path.name}: not valid JSON ({e})") from None
    except OSError as e:  # a directory named x.json, no permission: an input problem, not a write failure
        raise LabelmeError(f"{json_path.name}: cannot read it ({e.strerror or e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("shapes"), list):
        raise LabelmeError(f"{json_path.name}: not a labelme file (no 'shapes' list)")
    return doc, [check_shape(shape, f"{json_path.name} shape {k}") for k, shape in enumerate(doc["shapes"])]


def read_annotation(json_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 (H, W, 3), label int32 (H, W)) for one labelme JSON file; background where unlabelled."""
    doc, shapes = load_shapes(json_path)
    rgb = _read_image(doc, json_path)
    label = np.zeros(rgb.shape[:2], np.int32)
    for k, (name, kind, pts) in enumerate(shapes):
        _draw(label, kind, pts, label_id(name), f"{json_path.name} shape {k}")
    return rgb, label


def unknown_labels(json_paths) -> dict[str, list[str]]:
    """{unknown label: [files]} over all files (checked before anything is written). A malformed file or shape
    raises LabelmeError here, so it too is refused before anything is written."""
    unknown: dict[str, list[str]] = {}
    for path in json_paths:
        _, shapes = load_shapes(path)
        for name, _, _ in shapes:
            if label_id(name) is None:
                unknown.setdefault(name, [])
                if path.name not in unknown[name]:
                    unknown[name].append(path.name)
    return unknown


def referenced_images(json_paths) -> list[tuple[str, Path]]:
    """(what, path) of every image file read through `imagePath` (files without embedded imageData): inputs too,
    which an output of the same command must not replace."""
    found = []
    for path in json_paths:
        doc, _ = load_shapes(path)
        if not doc.get("imageData"):
            found.append((f"imagePath of {path.name}", path.parent / str(doc.get("imagePath", ""))))
    return found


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
