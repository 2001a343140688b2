"""Scores from a fixed confusion example, checked against their definitions worked out by hand."""

import numpy as np
import pytest

from vitjax import metrics

# 5 classes: 0-2 in the ground truth, 3 only predicted (never true), 4 in neither; the last patch is ignored.
Y_TRUE = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, -1])
Y_PRED = np.array([0, 1, 0, 1, 3, 2, 2, 0, 3, 4])


def test_confusion_matrix_counts_and_ignores():
    cm = metrics.confusion_matrix(Y_TRUE.reshape(2, 5), Y_PRED.reshape(2, 5), num_classes=5)
    expected = np.zeros((5, 5), int)
    expected[0, 0], expected[0, 1] = 2, 1
    expected[1, 1], expected[1, 3] = 1, 1
    expected[2, 2], expected[2, 0], expected[2, 3] = 2, 1, 1
    np.testing.assert_array_equal(cm, expected)
    assert cm.sum() == 9  # the -1 patch is not counted


def test_scores_follow_sklearn_conventions():
    s = metrics.scores(metrics.confusion_matrix(Y_TRUE, Y_PRED, 5))
    # recall over classes in y_true only (0, 1, 2): 2/3, 1/2, 2/4
    assert s["macc"] == pytest.approx((2 / 3 + 1 / 2 + 2 / 4) / 3, abs=1e-12)
    # IoU tp/(tp+fp+fn) over y_true ∪ y_pred = {0, 1, 2, 3}; class 3 scores 0, class 4 is not averaged
    assert s["miou"] == pytest.approx((2 / 4 + 1 / 3 + 2 / 4 + 0) / 4, abs=1e-12)
    # F1 2tp/(2tp+fp+fn) over the same four classes
    assert s["f1"] == pytest.approx((4 / 6 + 2 / 4 + 4 / 6 + 0) / 4, abs=1e-12)
    assert s["acc"] == pytest.approx(5 / 9, abs=1e-12)


def test_perfect_prediction_scores_one():
    y = np.array([0, 1, 1, 2, -1])
    s = metrics.scores(metrics.confusion_matrix(y, np.where(y < 0, 0, y), 4))
    assert s == {"macc": 1.0, "miou": 1.0, "f1": 1.0, "acc": 1.0}


def test_per_class_marks_absent_classes_nan():
    pc = metrics.per_class(metrics.confusion_matrix(Y_TRUE, Y_PRED, 5))
    assert pc["recall"][:3] == pytest.approx([2 / 3, 1 / 2, 1 / 2])
    assert np.isnan(pc["recall"][3]) and np.isnan(pc["recall"][4]) and np.isnan(pc["iou"][4])
    assert pc["iou"][3] == 0.0


def test_refusals():
    with pytest.raises(ValueError, match="outside 0..4"):
        metrics.confusion_matrix([0, 5], [0, 0], 5)
    with pytest.raises(ValueError, match="y_true has 2 elements, y_pred 3"):
        metrics.confusion_matrix([0, 1], [0, 1, 1], 5)
    with pytest.raises(ValueError, match="empty confusion matrix"):
        metrics.scores(np.zeros((3, 3)))
