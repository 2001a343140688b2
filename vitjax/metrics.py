"""Segmentation scores from a confusion matrix over pooled patches.

`confusion_matrix` counts (true, predicted) pairs; patches labelled -1 (`__ignore__`) are skipped. Scores follow
scikit-learn's conventions exactly, with labels = the classes present in y_true or y_pred (a class in neither is
left out of every average):

    macc  = balanced_accuracy_score: mean recall tp/(tp+fn) over classes present in the ground truth
            (a class only ever predicted, never true, has no recall and is not averaged)
    miou  = jaccard_score(average="macro"): mean tp/(tp+fp+fn) over classes in y_true ∪ y_pred
    f1    = f1_score(average="macro"): mean 2tp/(2tp+fp+fn) over classes in y_true ∪ y_pred
            (a class predicted but never true scores 0 for IoU and F1 and counts in the mean)
"""

from __future__ import annotations

import numpy as np

from vitjax.classes import IGNORE_ID

IGNORE = IGNORE_ID


def confusion_matrix(y_true, y_pred, num_classes: int) -> np.ndarray:
    """(C, C) int64 counts, rows = ground truth, columns = prediction. Any shapes, equal; -1 in y_true ignored."""
    y_true = np.asarray(y_true).reshape(-1).astype(np.int64)
    y_pred = np.asarray(y_pred).reshape(-1).astype(np.int64)
    if y_true.shape != y_pred.shape:
        raise ValueError(f"y_true has {y_true.size} elements, y_pred {y_pred.size}")
    keep = y_true != IGNORE
    y_true, y_pred = y_true[keep], y_pred[keep]
    for name, y in (("y_true", y_true), ("y_pred", y_pred)):
        if y.size and (y.min() < 0 or y.max() >= num_classes):
            bad = sorted(set(y[(y < 0) | (y >= num_classes)].tolist()))[:5]
            raise ValueError(f"{name} has labels outside 0..{num_classes - 1}: {bad}")
    return np.bincount(y_true * num_classes + y_pred, minlength=num_classes**2).reshape(num_classes, num_classes)


def scores(cm) -> dict[str, float]:
    """{"macc", "miou", "f1", "acc"} from a confusion matrix (see the module docstring for absent classes)."""
    cm = np.asarray(cm, np.float64)
    tp = np.diag(cm)
    true = cm.sum(axis=1)  # tp + fn
    pred = cm.sum(axis=0)  # tp + fp
    total = cm.sum()
    if total == 0:
        raise ValueError("empty confusion matrix: no labelled patches")
    in_true = true > 0
    in_union = in_true | (pred > 0)
    fp_fn = true + pred - 2 * tp
    return {
        "macc": float(np.mean(tp[in_true] / true[in_true])),
        "miou": float(np.mean(tp[in_union] / (tp + fp_fn)[in_union])),
        "f1": float(np.mean(2 * tp[in_union] / (2 * tp + fp_fn)[in_union])),
        "acc": float(tp.sum() / total),
    }


def per_class(cm) -> dict[str, list]:
    """Per-class recall and IoU (NaN for a class absent from both y_true and y_pred; recall NaN if not true)."""
    cm = np.asarray(cm, np.float64)
    tp, true, pred = np.diag(cm), cm.sum(axis=1), cm.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.where(true > 0, tp / true, np.nan)
        iou = np.where(true + pred > 0, tp / (true + pred - tp), np.nan)
    return {"recall": recall.tolist(), "iou": iou.tolist()}
