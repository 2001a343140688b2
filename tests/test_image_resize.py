"""The in-graph resize against cv2.resize INTER_LINEAR on camera-sized frames."""

import cv2
import jax
import numpy as np
import pytest

from vitjax import image_resize


def frame(shape):
    rng = np.random.default_rng(0)
    f = cv2.GaussianBlur(rng.integers(0, 256, (*shape, 3), dtype=np.uint8), (5, 5), 0)
    f[shape[0] // 2 :, : shape[1] // 3] = 255  # hard edges too
    return f


@pytest.mark.parametrize(
    "src, dst, share_off_by_one",
    [((480, 640), (240, 240), 0.0), ((480, 640), (480, 480), 0.0), ((480, 640), (960, 960), 1e-3),
     ((120, 160), (64, 96), 1e-3)],
)
def test_matches_cv2_inter_linear(src, dst, share_off_by_one):
    f = frame(src)
    ref = cv2.resize(f, (dst[1], dst[0]), interpolation=cv2.INTER_LINEAR).astype(np.int32)
    ours = np.asarray(jax.jit(image_resize.resize_linear, static_argnums=1)(f, dst))
    assert ours.dtype == np.uint8 and ours.shape == ref.shape
    diff = np.abs(ours.astype(np.int32) - ref)
    assert diff.max() <= 1
    assert (diff > 0).mean() <= share_off_by_one


def test_weights_sum_to_one():
    for a, b in [(480, 240), (640, 480), (100, 333)]:
        _, _, w0, w1 = image_resize.linear_taps(a, b)
        np.testing.assert_array_equal(w0 + w1, image_resize.COEF_ONE)
