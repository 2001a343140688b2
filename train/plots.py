"""curves.png and predictions.png drawn with OpenCV (no matplotlib).

    curves(records, path)       two panels over the global epoch: losses (train, val); val mAcc / mIoU / F1
    predictions(rows, path)     per test frame: image | ground truth overlay | prediction overlay
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vitjax.classes import voc_colormap

CLASS_COLOURS = voc_colormap()  # (256, 3) RGB per class id, the project's label colours; ignore (-1) uncoloured
SERIES_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)]  # RGB


def panel(series: dict, title: str, boundaries, size=(640, 300)) -> np.ndarray:
    """One line chart, RGB uint8 (H, W, 3). series: {name: (xs, ys)}."""
    w, h = size
    left, right, top, bottom = 60, 20, 30, 35
    img = np.full((h, w, 3), 255, np.uint8)
    xs_all = np.concatenate([np.asarray(x, float) for x, _ in series.values()] or [np.zeros(1)])
    ys_all = np.concatenate([np.asarray(y, float) for _, y in series.values()] or [np.zeros(1)])
    ys_all = ys_all[np.isfinite(ys_all)] if np.isfinite(ys_all).any() else np.zeros(1)
    x0, x1 = float(xs_all.min()), float(max(xs_all.max(), xs_all.min() + 1))
    y0, y1 = float(ys_all.min()), float(ys_all.max())
    if y1 - y0 < 1e-9:
        y0, y1 = y0 - 0.5, y1 + 0.5
    px = lambda x: int(left + (x - x0) / (x1 - x0) * (w - left - right))  # noqa: E731
    py = lambda y: int(h - bottom - (y - y0) / (y1 - y0) * (h - top - bottom))  # noqa: E731
    grey, black = (200, 200, 200), (0, 0, 0)
    for i in range(5):
        yv = y0 + (y1 - y0) * i / 4
        cv2.line(img, (left, py(yv)), (w - right, py(yv)), grey, 1)
        cv2.putText(img, f"{yv:.3g}", (4, py(yv) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, black, 1, cv2.LINE_AA)
    for i in range(6):
        xv = x0 + (x1 - x0) * i / 5
        cv2.putText(img, f"{xv:.0f}", (px(xv) - 8, h - bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, black, 1,
                    cv2.LINE_AA)
    for b in boundaries:
        cv2.line(img, (px(b), top), (px(b), h - bottom), (150, 150, 150), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), black, 1)
    for k, (name, (xs, ys)) in enumerate(series.items()):
        colour = SERIES_COLOURS[k % len(SERIES_COLOURS)]
        pts = np.array([(px(x), py(y)) for x, y in zip(xs, ys) if np.isfinite(y)], np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, tuple(int(v) for v in p), 2, colour, -1)
        cv2.putText(img, name, (left + 10 + 110 * k, top - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)
    cv2.putText(img, title, (w - right - 8 * len(title), top - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, black, 1,
                cv2.LINE_AA)
    return img


def curves(records: list[dict], path) -> Path:
    """records: metrics.jsonl entries ({"phase", "epoch", "train_loss", "val_loss", "val_macc", ...})."""
    xs, boundaries = [], []
    for i, r in enumerate(records):
        if i and r["phase"] != records[i - 1]["phase"]:
            boundaries.append(i + 0.5)
        xs.append(i + 1)

    def col(key):
        return xs, [r.get(key, float("nan")) for r in records]

    top = panel({"train loss": col("train_loss"), "val loss": col("val_loss")}, "NLL per epoch", boundaries)
    bottom = panel({"val mAcc": col("val_macc"), "val mIoU": col("val_miou"), "val F1": col("val_f1")},
                    "validation (head | finetune)", boundaries)
    path = Path(path)
    cv2.imwrite(str(path), np.concatenate([top, bottom])[:, :, ::-1])
    return path


def overlay(image, patch_labels, alpha: float = 0.55) -> np.ndarray:
    """image (R, R, 3) uint8, patch_labels (R/8, R/8) -> image with class colours blended in.

    Background (0, black in the VOC map) and ignore (-1) are left untouched, so only objects are coloured."""
    s = image.shape[0] // patch_labels.shape[0]
    full = np.repeat(np.repeat(patch_labels, s, axis=0), s, axis=1)  # x8 nearest, like the paper's display
    colours = CLASS_COLOURS[np.clip(full, 0, len(CLASS_COLOURS) - 1)].astype(np.float32)
    out = image.astype(np.float32)
    mask = (full > 0)[..., None]
    out = np.where(mask, (1 - alpha) * out + alpha * colours, out)
    return out.astype(np.uint8)


def predictions(rows, path) -> Path:
    """rows: [(image (R, R, 3), truth (R/8, R/8), prediction (R/8, R/8))] -> one PNG grid."""
    tiles = [np.concatenate([img, overlay(img, t), overlay(img, p)], axis=1) for img, t, p in rows]
    grid = np.concatenate(tiles, axis=0)
    zoom = max(1, -(-192 // rows[0][0].shape[0]))  # small training resolutions: enlarge (nearest) for display
    grid = np.repeat(np.repeat(grid, zoom, axis=0), zoom, axis=1)
    for k, name in enumerate(("image", "ground truth", "prediction")):
        x = k * rows[0][0].shape[1] * zoom + 4
        cv2.putText(grid, name, (x, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    path = Path(path)
    cv2.imwrite(str(path), grid[:, :, ::-1])
    return path
