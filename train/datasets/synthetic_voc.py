"""A small synthetic VOC-layout dataset whose pixel colours encode the label: for tests and smoke runs.

    python -m train.datasets.synthetic_voc --out runs/synthetic_voc [--size 64] [--train 12] [--val 4] [--test 4] [--seed 0]

Each image is a background of class 0 with a few axis-aligned rectangles of other classes, each class painted in
its own colour (`PALETTE`) plus mild noise; a 4-pixel border is labelled -1 (`__ignore__`). Class names are the
Duckietown classes of the paper. Not a substitute for the simulator dataset: it only shows the pipeline learns.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from cli.exit_codes import EXIT_REFUSED
from vitjax.classes import CLASS_NAMES

# The colour each class is painted with in the synthetic *images* (what the model must learn to read), not the
# label colours: those are vitjax.classes.voc_colormap, as everywhere else.
PALETTE = np.array(
    [[40, 40, 40], [230, 200, 20], [240, 240, 240], [200, 30, 30], [30, 30, 200], [250, 140, 0], [200, 150, 120]],
    np.uint8,
)


def sample(rng: np.random.Generator, size: int, num_classes: int = len(CLASS_NAMES)):
    """(image uint8 (size, size, 3) RGB, label int32 (size, size))."""
    label = np.zeros((size, size), np.int32)
    for _ in range(int(rng.integers(2, 5))):
        c = int(rng.integers(1, num_classes))
        h, w = rng.integers(size // 6, size // 2, size=2)
        y, x = rng.integers(0, size - h), rng.integers(0, size - w)
        label[y : y + h, x : x + w] = c
    image = PALETTE[label].astype(np.int16) + rng.integers(-12, 13, size=(size, size, 3))
    label[:4], label[-4:], label[:, :4], label[:, -4:] = -1, -1, -1, -1
    return np.clip(image, 0, 255).astype(np.uint8), label


def write(out, size: int = 64, counts=(("train", 12), ("val", 4), ("test", 4)), seed: int = 0) -> Path:
    out = Path(out)
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    (out / "class_names.txt").write_text("\n".join(CLASS_NAMES) + "\n")  # as labelme2voc writes it
    for split, n in counts:
        (out / split / "JPEGImages").mkdir(parents=True, exist_ok=True)
        (out / split / "SegmentationClass").mkdir(parents=True, exist_ok=True)
        for i in range(n):
            image, label = sample(rng, size)
            # PNG keeps the colours exact; the loader accepts .jpg, .jpeg and .png under JPEGImages/
            cv2.imwrite(str(out / split / "JPEGImages" / f"{i:04d}.png"), image[:, :, ::-1])
            np.save(out / split / "SegmentationClass" / f"{i:04d}.npy", label)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.datasets.synthetic_voc", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--train", type=int, default=12)
    parser.add_argument("--val", type=int, default=4)
    parser.add_argument("--test", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.size < 16 or min(args.train, args.val, args.test) < 1:
        print("synthetic_voc: error: --size must be >= 16 and every split needs >= 1 image", file=sys.stderr)
        return EXIT_REFUSED
    write(args.out, args.size, (("train", args.train), ("val", args.val), ("test", args.test)), args.seed)
    print(f"wrote {args.out}: {args.train}/{args.val}/{args.test} synthetic {args.size}x{args.size} images")
    return 0


if __name__ == "__main__":
    sys.exit(main())
