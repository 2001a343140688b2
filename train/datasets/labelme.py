"""Read labelme JSON annotations into (image, class map) pairs, as labelme2voc rasterises them.

Shapes are drawn in file order, later shapes over earlier ones: polygon, rectangle, circle (centre and a
point on the rim), line/linestrip (10 px wide) and point (radius 5). Label names must be the project's classes
or `__ignore__` (id -1); anything else is refused before any file is written, naming each unknown label.
Every shape is checked first, in every file: an object with a string `label`, a known `shape_type` (absent or
null: polygon) and `points` a list of [x, y] pairs of finite numbers, as many as the type takes (polygon >= 3,
rectangle and circle 2, line and linestrip >= 2, point 1), none more than one image size beyond the image's edge
(so no circle radius or coordinate overflows the rasteriser); a malformed one is refused naming the file and the
shape's index. `imageHeight` and `imageWidth` must be whole numbers 1..20000 and match the image.
The image comes from the embedded `imageData` when present, else from `imagePath` beside the JSON file; a
truncated or damaged one is refused (train.datasets.voc.decode_image), never imported as a grey-filled frame.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from pathlib import Path

import cv2
import numpy as np

from train.datasets.voc import MAX_IMAGE_SIDE, decode_image
from vitjax.classes import CLASS_ID, IGNORE_ID, IGNORE_NAME

LINE_WIDTH = 10
POINT_RADIUS = 5
# shape_type -> (fewest, most) points; labelme's types (its "mask" and "points" are not rasterised by labelme2voc)
POINT_COUNTS = {"polygon": (3, None), "rectangle": (2, 2), "circle": (2, 2), "line": (2, None),
                "linestrip": (2, None), "point": (1, 1)}


class LabelmeError(ValueError):
    """An annotation that cannot be imported. One line."""


def label_id(name: str) -> int | None:
    return IGNORE_ID if name == IGNORE_NAME else CLASS_ID.get(name)


def _read_image(doc: dict, json_path: Path) -> np.ndarray:
    if doc.get("imageData"):
        try:
            data = base64.b64decode(doc["imageData"])
        except (binascii.Error, TypeError, ValueError):  # not base64, or not even a string
            raise LabelmeError(f"{json_path.name}: imageData is not base64 image data") from None
        source = "embedded imageData"
    else:
        image_path = json_path.parent / str(doc.get("imagePath", ""))
        source = str(image_path)
        try:
            data = image_path.read_bytes() if image_path.is_file() else None
        except (OSError, ValueError) as e:  # no permission; a NUL in imagePath
            raise LabelmeError(f"{json_path.name}: cannot read the image ({source}): "
                               f"{getattr(e, 'strerror', None) or e}") from None
        if data is None:
            raise LabelmeError(f"{json_path.name}: cannot decode the image ({source}): no such file")
    bgr, problem = decode_image(data)
    if bgr is None:
        raise LabelmeError(f"{json_path.name}: cannot decode the image ({source}): {problem}")
    height, width = image_size(doc, json_path)
    if bgr.shape[:2] != (height, width):
        raise LabelmeError(f"{json_path.name}: imageHeight x imageWidth say {height}x{width} but the image ({source}) "
                           f"is {bgr.shape[0]}x{bgr.shape[1]}: the shapes were drawn on another image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _show(value, limit: int = 60) -> str:
    """A JSON value as the file spells it, cut to one short line."""
    text = json.dumps(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(v) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, int):
        return True  # any size: compared with the image's bounds before it becomes a float
    return isinstance(v, float) and math.isfinite(v)


def image_size(doc: dict, json_path: Path) -> tuple[int, int]:
    """(imageHeight, imageWidth) of a labelme document, each a whole number 1..MAX_IMAGE_SIDE."""
    size = []
    for key in ("imageHeight", "imageWidth"):
        if key not in doc or doc[key] is None:
            raise LabelmeError(f"{json_path.name}: {key} is missing (labelme writes the image's size)")
        v = doc[key]
        if isinstance(v, float) and math.isfinite(v) and v.is_integer():
            v = int(v)  # 480.0 from another tool
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= MAX_IMAGE_SIDE:
            raise LabelmeError(f"{json_path.name}: {key} must be a whole number of pixels 1..{MAX_IMAGE_SIDE}, "
                               f"got {_show(doc[key])}")
        size.append(int(v))
    return size[0], size[1]


def check_shape(shape, where: str, size: tuple[int, int] | None = None) -> tuple[str, str, np.ndarray]:
    """(label, shape_type, points (N, 2) float64) of one labelme shape; LabelmeError naming `where` otherwise.
    size: the image's (height, width); points more than one image size beyond its edge are refused."""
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
    if kind not in POINT_COUNTS:
        raise LabelmeError(f"{where}: unsupported shape_type {_show(kind)} (known: {', '.join(POINT_COUNTS)})")
    if "points" not in shape:
        raise LabelmeError(f"{where} has no points")
    pts = shape["points"]
    if not (isinstance(pts, list) and pts
            and all(isinstance(p, list) and len(p) == 2 and all(map(_is_number, p)) for p in pts)):
        raise LabelmeError(f"{where}: points must be a non-empty list of [x, y] number pairs, got {_show(pts)}")
    fewest, most = POINT_COUNTS[kind]
    if len(pts) < fewest or (most is not None and len(pts) > most):
        wanted = f"{fewest}" if fewest == most else f"at least {fewest}"
        raise LabelmeError(f"{where}: a {kind} takes {wanted} point{'s' * (wanted != '1')}, got {len(pts)}")
    if size is not None:
        height, width = size
        for j, (x, y) in enumerate(pts):
            if not (-width <= x <= 2 * width and -height <= y <= 2 * height):
                raise LabelmeError(f"{where}: point {j} {_show([x, y], 50)} lies far outside the {width}x{height} "
                                   "image (more than one image size beyond its edge)")
    return label, kind, np.asarray(pts, np.float64)


def _draw(label: np.ndarray, kind: str, pts: np.ndarray, value: int, where: str) -> None:
    ipts = np.round(pts).astype(np.int32)
    if kind == "polygon":
        cv2.fillPoly(label, [ipts], value)
    elif kind == "rectangle" and len(ipts) == 2:
        cv2.rectangle(label, tuple(ipts[0]), tuple(ipts[1]), value, -1)
    elif kind == "circle" and len(pts) == 2:  # check_shape bounds the rim point, so the radius fits an int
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
    except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError, a 5000-digit number; [[[[...
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise LabelmeError(f"{json_path.name}: not valid JSON ({text})") from None
    except OSError as e:  # a directory named x.json, no permission: an input problem, not a write failure
        raise LabelmeError(f"{json_path.name}: cannot read it ({e.strerror or e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("shapes"), list):
        raise LabelmeError(f"{json_path.name}: not a labelme file (no 'shapes' list)")
    size = image_size(doc, json_path)
    return doc, [check_shape(shape, f"{json_path.name} shape {k}", size) for k, shape in enumerate(doc["shapes"])]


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
