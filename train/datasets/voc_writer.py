"""Write a labelled dataset in the VOC layout labelme2voc produces, split 70/15/15.

    OUT/class_names.txt                     _background_, yellow-lane, ... (id = line index)
    OUT/<split>/class_names.txt             the same, so every split is a complete labelme2voc output
    OUT/<split>/JPEGImages/<stem>.jpg
    OUT/<split>/SegmentationClass/<stem>.npy          int8 (H, W) class ids, -1 = ignore
    OUT/<split>/SegmentationClassPNG/<stem>.png       the ids in the VOC colour map
    OUT/<split>/SegmentationClassVisualization/<stem>.jpg   image with the labels blended over it
    OUT/contact_sheet.png                   every visualisation, small, split by split
    OUT/dataset.json                        how it was made, class pixel frequencies

The whole directory is written atomically (vitjax.atomic_dir). An existing OUT is replaced only when it is
empty or is a dataset this writer made (dataset.json as above, and only the entries listed above): see
`DATASET_OWNER`.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from vitjax.atomic_dir import atomic_directory, directory_owner
from vitjax.classes import CLASS_NAMES, IGNORE_COLOUR, IGNORE_ID, IGNORE_NAME, voc_colormap

SPLITS = ("train", "val", "test")
SOURCES = ("labelme", "gym-duckietown")  # dataset.json "source" of the two importers (make_dataset labelme/sim)
JPEG_QUALITY = 95  # JPEGImages/: the frames as the camera pipeline would keep them
# dataset.json carries no format tag (and the bundled dataset must stay byte-identical to what the command
# writes), so ours are recognised by the fields _Writer always writes.
RECORD_FIELDS = ("source", "n", "split_seed", "splits", "class_pixel_frequency")
ENTRIES = ("class_names.txt", "contact_sheet.png", "dataset.json", *SPLITS)


def _is_our_record(record: dict) -> bool:
    return record.get("source") in SOURCES and all(k in record for k in RECORD_FIELDS)


DATASET_OWNER = directory_owner("vitjax dataset", "dataset.json", _is_our_record, ENTRIES)


def colorize(label: np.ndarray) -> np.ndarray:
    """(H, W) ids -> (H, W, 3) uint8 RGB; ignore in VOC's void colour."""
    rgb = voc_colormap()[np.clip(label, 0, 255)]
    rgb[label == IGNORE_ID] = IGNORE_COLOUR
    return rgb


def overlay(rgb: np.ndarray, label: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """Image with the label colours blended over the labelled (non-background) pixels, and a legend."""
    out = rgb.astype(np.float32)
    fg = label != 0
    out[fg] = (1 - alpha) * out[fg] + alpha * colorize(label)[fg]
    out = out.astype(np.uint8)
    present = [i for i in range(1, len(CLASS_NAMES)) if (label == i).any()]
    for row, i in enumerate(present):
        y = 16 + 18 * row
        colour = tuple(int(c) for c in voc_colormap()[i])
        cv2.rectangle(out, (6, y - 11), (18, y + 1), colour, -1)
        cv2.putText(out, CLASS_NAMES[i], (22, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def split_of(n: int, seed: int = 42, fractions=(0.7, 0.15, 0.15)) -> list[str]:
    """The split name of each of n samples: a seeded shuffle cut 70/15/15 (100 -> 70/15/15)."""
    order = np.random.default_rng(seed).permutation(n)
    n_train = int(round(fractions[0] * n))
    n_val = int(round(fractions[1] * n))
    names = [""] * n
    for rank, i in enumerate(order):
        names[i] = "train" if rank < n_train else "val" if rank < n_train + n_val else "test"
    return names


def write_dataset(out_dir, n: int, samples, *, seed: int = 42, overwrite: bool = False, info=None,
                  inputs=()) -> dict:
    """Write `samples` atomically: an iterable of (index in 0..n-1, stem, rgb uint8 (H, W, 3), label int (H, W)),
    in any order. The index picks the split. Returns the dataset.json record. Nothing appears at `out_dir`
    unless all n samples were written. `inputs`: (flag, path) pairs the output must keep clear of."""
    with atomic_directory(out_dir, overwrite=overwrite, owner=DATASET_OWNER, inputs=inputs, flag="--out") as tmp:
        writer = _Writer(tmp, n, seed, info)
        seen = set()
        for index, stem, rgb, label in samples:
            writer.add(index, stem, rgb, label)
            seen.add(index)
        if seen != set(range(n)):
            raise ValueError(f"expected samples 0..{n - 1}, got {len(seen)} of them")
        return writer.finish()


class _Writer:
    def __init__(self, tmp: Path, n: int, seed: int, info: dict | None):
        self.tmp = tmp
        self.splits = split_of(n, seed)
        self.counts = np.zeros(len(CLASS_NAMES) + 1, np.int64)  # last bin: ignore
        self.written: dict[str, list[str]] = {s: [] for s in SPLITS}
        self.info = dict(info or {}, n=n, split_seed=seed)
        names = "\n".join(CLASS_NAMES) + "\n"
        (self.tmp / "class_names.txt").write_text(names)
        for split in SPLITS:
            for sub in ("JPEGImages", "SegmentationClass", "SegmentationClassPNG", "SegmentationClassVisualization"):
                (self.tmp / split / sub).mkdir(parents=True)
            (self.tmp / split / "class_names.txt").write_text(names)

    def add(self, index: int, stem: str, rgb: np.ndarray, label: np.ndarray) -> None:
        if rgb.shape[:2] != label.shape:
            raise ValueError(f"{stem}: image {rgb.shape[:2]} and label {label.shape} sizes differ")
        d = self.tmp / self.splits[index]
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(d / "JPEGImages" / f"{stem}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        np.save(d / "SegmentationClass" / f"{stem}.npy", label.astype(np.int8))  # ids -1..6
        cv2.imwrite(str(d / "SegmentationClassPNG" / f"{stem}.png"), cv2.cvtColor(colorize(label), cv2.COLOR_RGB2BGR))
        vis = cv2.cvtColor(overlay(rgb, label), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(d / "SegmentationClassVisualization" / f"{stem}.jpg"), vis, [cv2.IMWRITE_JPEG_QUALITY, 80])
        self.counts += np.bincount(np.where(label == IGNORE_ID, len(CLASS_NAMES), label).ravel(),
                                   minlength=len(CLASS_NAMES) + 1)
        self.written[self.splits[index]].append(stem)
        self.written[self.splits[index]].sort()

    def finish(self) -> dict:
        total = max(int(self.counts.sum()), 1)
        freq = {name: float(c) / total for name, c in zip((*CLASS_NAMES, IGNORE_NAME), self.counts)}
        self.info |= {"splits": {s: len(v) for s, v in self.written.items()}, "class_pixel_frequency": freq}
        (self.tmp / "dataset.json").write_text(json.dumps(self.info, indent=2) + "\n")
        sheet = contact_sheet(self.tmp, self.written)
        cv2.imwrite(str(self.tmp / "contact_sheet.png"), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        return self.info


def contact_sheet(root: Path, written: dict[str, list[str]], cols: int = 10, width: int = 128) -> np.ndarray:
    """BGR grid of every visualisation, titled with split/stem."""
    tiles = []
    for split in SPLITS:
        for stem in written[split]:
            img = cv2.imread(str(root / split / "SegmentationClassVisualization" / f"{stem}.jpg"))
            h = int(round(img.shape[0] * width / img.shape[1]))
            img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
            cv2.putText(img, f"{split}/{stem}", (3, h - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1)
            tiles.append(img)
    if not tiles:
        return np.zeros((8, 8, 3), np.uint8)
    h = max(t.shape[0] for t in tiles)
    tiles = [cv2.copyMakeBorder(t, 0, h - t.shape[0], 0, 0, cv2.BORDER_CONSTANT) for t in tiles]
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    return np.concatenate([np.concatenate(tiles[i : i + cols], 1) for i in range(0, len(tiles), cols)], 0)
