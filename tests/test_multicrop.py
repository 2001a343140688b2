"""DINO's multi-crop augmentation: shapes, determinism, and each operation on known inputs."""

import dataclasses

import cv2
import numpy as np
import pytest

from train.pretrain import multicrop as mc

OFF = mc.MultiCropConfig(global_size=32, local_size=16, local_crops_number=3, global_crops_scale=(1.0, 1.0),
                         p_flip=0.0, p_jitter=0.0, p_grayscale=0.0, blur=(0.0, 0.0, 0.0), p_solarize=0.0)


def _image(seed=0, h=48, w=48):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_shapes_and_determinism():
    cfg = mc.MultiCropConfig(global_size=64, local_size=24, local_crops_number=6)
    image = _image(0, 60, 80)
    g, loc = mc.multicrop(image, mc.sample_rng(0, 3, 7), cfg)
    assert g.shape == (2, 64, 64, 3) and loc.shape == (6, 24, 24, 3) and g.dtype == loc.dtype == np.uint8
    g2, loc2 = mc.multicrop(image, mc.sample_rng(0, 3, 7), cfg)
    np.testing.assert_array_equal(g, g2)
    np.testing.assert_array_equal(loc, loc2)
    g3, _ = mc.multicrop(image, mc.sample_rng(0, 4, 7), cfg)  # another epoch: other crops
    assert not np.array_equal(g, g3)
    _, none = mc.multicrop(image, mc.sample_rng(0, 0, 0), dataclasses.replace(cfg, local_crops_number=0))
    assert none.shape == (0, 24, 24, 3)


def test_whole_image_crop_is_a_bicubic_resize():
    image = _image(1)
    g, _ = mc.multicrop(image, mc.sample_rng(0, 0, 0), OFF)  # scale (1, 1) on a square: the whole frame
    want = cv2.resize(image, (32, 32), interpolation=cv2.INTER_CUBIC)
    np.testing.assert_array_equal(g[0], want)
    np.testing.assert_array_equal(g[1], want)
    g, _ = mc.multicrop(image, mc.sample_rng(0, 0, 0), dataclasses.replace(OFF, p_flip=1.0))
    np.testing.assert_array_equal(g[0], want[:, ::-1])


def test_crop_box_follows_the_scale_range():
    rng = np.random.default_rng(0)
    for _ in range(200):
        top, left, h, w = mc.crop_params(rng, 100, 100, (0.05, 0.4), mc.RRC_RATIO)
        assert 0.05 * 0.8 <= h * w / 1e4 <= 0.4 * 1.2 and 3 / 4 * 0.8 <= w / h <= 4 / 3 * 1.2
        assert top + h <= 100 and left + w <= 100


def test_solarisation_only_on_the_second_global_view():
    image = _image(2)
    g, loc = mc.multicrop(image, mc.sample_rng(0, 0, 0), dataclasses.replace(OFF, p_solarize=1.0))
    want = cv2.resize(image, (32, 32), interpolation=cv2.INTER_CUBIC)
    np.testing.assert_array_equal(g[0], want)
    np.testing.assert_array_equal(g[1], mc.solarize(want))
    np.testing.assert_array_equal(mc.solarize(np.array([0, 127, 128, 255], np.uint8)), [0, 127, 127, 0])


def test_blur_probability_per_view():
    image = _image(3)
    want = cv2.resize(image, (32, 32), interpolation=cv2.INTER_CUBIC)
    g, _ = mc.multicrop(image, mc.sample_rng(0, 0, 0), dataclasses.replace(OFF, blur=(1.0, 0.0, 0.0)))
    assert not np.array_equal(g[0], want) and g[0].std() < want.std()  # blurred: smoother
    np.testing.assert_array_equal(g[1], want)
    impulse = np.zeros((21, 21, 3), np.uint8)
    impulse[10, 10] = 255
    out = mc.gaussian_blur(impulse, 1.0).astype(float)[..., 0]
    assert out[10, 10] < 255 and out[10, 9] == out[10, 11] == out[9, 10] > 0
    assert out.sum() == pytest.approx(255, rel=0.05)


def test_colour_operations_on_known_pixels():
    red = np.full((2, 2, 3), (255, 0, 0), np.uint8)
    assert mc.grayscale(red)[0, 0] == 76  # 0.299 * 255
    np.testing.assert_array_equal(mc.adjust_brightness(np.array([[[200, 100, 250]]], np.uint8), 1.2), [[[240, 120, 255]]])
    img = _image(4, 8, 8)
    flat = mc.adjust_contrast(img, 0.0)
    assert (flat == flat[0, 0, 0]).all() and flat[0, 0, 0] == round(float(mc.grayscale(img).mean()))
    grey = mc.adjust_saturation(img, 0.0)
    np.testing.assert_array_equal(grey[..., 0], mc.grayscale(img))
    np.testing.assert_array_equal(mc.adjust_saturation(img, 1.0), img)
    np.testing.assert_array_equal(mc.adjust_hue(red, 0.0), red)
    cyan = mc.adjust_hue(red, 0.5)[0, 0]
    assert cyan[0] < 10 and cyan[1] > 245 and cyan[2] > 245
    g, _ = mc.multicrop(_image(5), mc.sample_rng(0, 0, 0), dataclasses.replace(OFF, p_grayscale=1.0))
    assert (g[..., 0] == g[..., 1]).all() and (g[..., 1] == g[..., 2]).all()


def test_colour_jitter_draws_within_its_ranges():
    img = np.full((4, 4, 3), 100, np.uint8)  # grey: only brightness and contrast about the mean change it
    values = {int(mc.color_jitter(img, np.random.default_rng(k), (0.4, 0.4, 0.2, 0.1))[0, 0, 0]) for k in range(200)}
    assert min(values) >= 60 and max(values) <= 140 and len(values) > 20


def test_sizes_are_checked():
    assert mc.check_sizes(mc.MultiCropConfig(), 8) is None
    assert "local_size 90" in mc.check_sizes(mc.MultiCropConfig(local_size=90), 8)
    assert "global_crops_scale" in mc.check_sizes(mc.MultiCropConfig(global_crops_scale=(0.5, 0.2)), 8)


def test_zero_strengths_leave_their_operations_out():
    # hue 0 must not round-trip through 8-bit HSV (lossy), and no strength at all is the identity
    img = _image(6, 16, 16)
    for k in range(20):
        np.testing.assert_array_equal(mc.color_jitter(img, np.random.default_rng(k), (0.0, 0.0, 0.0, 0.0)), img)
    assert not np.array_equal(mc.adjust_hue(img, 0.0), img)  # why the skip matters: HSV loses values
    bright_only = {tuple(mc.color_jitter(img, np.random.default_rng(k), (0.4, 0.0, 0.0, 0.0))[0, 0]) for k in range(20)}
    assert len(bright_only) > 5
    cfg = dataclasses.replace(OFF, p_jitter=1.0, jitter=(0.0, 0.0, 0.0, 0.0))
    g, loc = mc.multicrop(img, mc.sample_rng(0, 0, 0), cfg)
    g0, loc0 = mc.multicrop(img, mc.sample_rng(0, 0, 0), OFF)
    np.testing.assert_array_equal(g, g0)
