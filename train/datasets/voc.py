"""A VOC-style segmentation split read into memory and validated before any training starts.

    DATA/class_names.txt                 `_background_` first (id 0), then one class per line (labelme2voc's
                                         file); a leading `__ignore__` line (labelme's labels.txt, id -1) is
                                         accepted and skipped
    DATA/<split>/JPEGImages/<name>.jpg   RGB frames (.jpg, .jpeg or .png)
    DATA/<split>/SegmentationClass/<name>.npy   int label map (H, W), same size as the image, ids in -1..C-1
    DATA/<split>/SegmentationClassPNG/<name>.png   used when the .npy is absent: class ids in the VOC colour map
                                         (`vitjax.classes.voc_colormap`), ignore in VOC's void colour (224, 224, 192)

Every problem is a `DatasetError` with a one-line message naming the file: a missing class_names.txt, a missing
or empty split, an image without its label file, an unreadable image or label, an image/label size mismatch,
label ids outside class_names.txt.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from vitjax.classes import BACKGROUND_NAME, IGNORE_COLOUR, IGNORE_NAME, voc_colormap
from vitjax.resolution import check_resolution as _check_resolution

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class DatasetError(ValueError):
    """Bad training data; the message is one line."""


@dataclasses.dataclass(frozen=True)
class Split:
    name: str
    images: tuple  # of uint8 (H, W, 3) RGB
    labels: tuple  # of int32 (H, W), -1 = ignore
    files: tuple  # stem of each sample

    def __len__(self):
        return len(self.images)


def read_class_names(data_dir) -> list[str]:
    """Class names without `__ignore__`: index = class id (0 = `_background_`)."""
    path = Path(data_dir) / "class_names.txt"
    if not path.is_file():
        raise DatasetError(f"{path} is missing (one class name per line, {BACKGROUND_NAME} first)")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if names and names[0] == IGNORE_NAME:
        names = names[1:]
    if not names or names[0] != BACKGROUND_NAME:
        got = repr(names[0]) if names else "nothing"
        raise DatasetError(f"{path}: the first class must be {BACKGROUND_NAME} (after an optional {IGNORE_NAME}), "
                           f"got {got}")
    if len(names) < 2:
        raise DatasetError(f"{path} names {len(names)} class; at least 2 are needed")
    if len(set(names)) != len(names) or IGNORE_NAME in names:
        raise DatasetError(f"{path} has duplicate class names or a misplaced {IGNORE_NAME}")
    return names


def _read_image(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"cannot read image {path}")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _read_label(path: Path) -> np.ndarray:
    try:
        label = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DatasetError(f"cannot read label file {path}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    if label.ndim != 2 or not (np.issubdtype(label.dtype, np.integer) or label.dtype == bool):
        raise DatasetError(f"{path}: a label map must be a 2-D integer array, got {label.dtype} {label.shape}")
    return label.astype(np.int32)


VOID_COLOUR = IGNORE_COLOUR  # VOC's name for it


def _read_label_png(path: Path, num_classes: int) -> np.ndarray:
    """A VOC colour-map PNG -> int32 ids; a colour outside the first `num_classes` palette entries is refused."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"cannot read label file {path}")
    rgb = bgr[:, :, ::-1].astype(np.int32)
    code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    palette = voc_colormap(num_classes).astype(np.int32)
    keys = np.concatenate([(palette[:, 0] << 16) | (palette[:, 1] << 8) | palette[:, 2],
                           [(VOID_COLOUR[0] << 16) | (VOID_COLOUR[1] << 8) | VOID_COLOUR[2]]])
    ids = np.concatenate([np.arange(num_classes), [-1]])
    order = np.argsort(keys)
    pos = np.clip(np.searchsorted(keys[order], code), 0, len(keys) - 1)
    found = keys[order][pos] == code
    if not found.all():
        y, x = np.argwhere(~found)[0]
        raise DatasetError(f"{path}: colour {tuple(int(v) for v in rgb[y, x])} at ({x}, {y}) is not a class of class_names.txt "
                           f"in the VOC colour map: label ids outside class_names.txt")
    return ids[order][pos].astype(np.int32)


def load_split(data_dir, split: str, num_classes: int | None = None) -> Split:
    """Read and check every sample of `split`; `num_classes` defaults to the count in class_names.txt."""
    data_dir = Path(data_dir)
    if num_classes is None:
        num_classes = len(read_class_names(data_dir))
    image_dir = data_dir / split / "JPEGImages"
    label_dir = data_dir / split / "SegmentationClass"
    if not image_dir.is_dir():
        raise DatasetError(f"split {split!r} is missing: no directory {image_dir}")
    paths = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise DatasetError(f"split {split!r} is empty: no images in {image_dir}")
    images, labels = [], []
    for path in paths:
        label_path = label_dir / f"{path.stem}.npy"
        png_path = data_dir / split / "SegmentationClassPNG" / f"{path.stem}.png"
        if label_path.is_file():
            label = _read_label(label_path)
        elif png_path.is_file():
            label_path, label = png_path, _read_label_png(png_path, num_classes)
        else:
            raise DatasetError(f"missing label file {label_path} for image {path.name}")
        image = _read_image(path)
        if image.shape[:2] != label.shape:
            raise DatasetError(
                f"size mismatch: image {path} is {image.shape[1]}x{image.shape[0]}, "
                f"label {label_path.name} is {label.shape[1]}x{label.shape[0]} (WxH)"
            )
        bad = (label < -1) | (label >= num_classes)
        if bad.any():
            ids = sorted(set(label[bad].tolist()))[:5]
            raise DatasetError(
                f"{label_path}: label ids {ids} are outside class_names.txt (-1..{num_classes - 1})"
            )
        images.append(image)
        labels.append(label)
    return Split(split, tuple(images), tuple(labels), tuple(p.stem for p in paths))


def check_resolution(resolution: int) -> None:
    """The project's rule (vitjax.resolution), raised as a DatasetError like every other data problem."""
    _check_resolution(resolution, error=DatasetError)
