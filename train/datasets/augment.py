"""The authors' training augmentations (albumentations 1.1 semantics) in OpenCV/numpy, on image and mask together.

    Resize(R, R) -> RandomResizedCrop(R, scale (0.25, 1), ratio (0.9, 1.1), p 0.75)
    -> ShiftScaleRotate(shift 0.4, scale 0.1, rotate 15 deg, reflect-101 border, p 0.25) -> HorizontalFlip(p 0.5)
    -> brightness jitter (factor U(0.5, 1.5), p 0.5) -> GaussianBlur(odd kernel 3..41, sigma from kernel, p 0.25)

The image is resampled bilinearly, the mask always with nearest-neighbour (a mask never gets interpolated
values); brightness and blur touch the image only. `targets` then takes the (R, R) mask to the patch grid
(R/8, R/8) with nearest-neighbour: each patch takes the label of its centre pixel (row 8i+4, column 8j+4).
Resizes use OpenCV's INTER_NEAREST_EXACT (pixel-centre convention, the same as the bilinear image resize), not
INTER_NEAREST as albumentations does: the latter samples floor(i * scale) and shifts the mask against the
image by up to half a source pixel. Everything is a function of an explicit `np.random.Generator`; the loader
(`train/datasets/loader.py`) derives one per sample from (seed, epoch, index), so a run is deterministic.
Albumentations' ColorJitter also defaults contrast/saturation/hue to 0.2; the paper names only brightness, and
only brightness is jittered here.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    p_crop: float = 0.75
    crop_scale: tuple[float, float] = (0.25, 1.0)
    crop_ratio: tuple[float, float] = (0.9, 1.1)
    p_ssr: float = 0.25
    shift: float = 0.4
    scale: float = 0.1
    rotate: float = 15.0
    p_flip: float = 0.5
    p_bright: float = 0.5
    brightness: float = 0.5
    p_blur: float = 0.25
    blur_kernel: tuple[int, int] = (3, 41)


NONE = AugmentConfig(p_crop=0, p_ssr=0, p_flip=0, p_bright=0, p_blur=0)  # Resize only (evaluation)


def resize(image, label, size: int):
    """image (H, W, 3) uint8 -> (size, size, 3) bilinear; label (H, W) -> (size, size) nearest."""
    img = cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR)
    lab = cv2.resize(label.astype(np.int16), (size, size), interpolation=cv2.INTER_NEAREST_EXACT)
    return img, lab


def crop_params(rng: np.random.Generator, height: int, width: int, scale, ratio):
    """albumentations' RandomResizedCrop.get_params: (top, left, h, w); 10 tries, then a central crop."""
    area = height * width
    for _ in range(10):
        target_area = rng.uniform(*scale) * area
        aspect = math.exp(rng.uniform(math.log(ratio[0]), math.log(ratio[1])))
        w = int(round(math.sqrt(target_area * aspect)))
        h = int(round(math.sqrt(target_area / aspect)))
        if 0 < w <= width and 0 < h <= height:
            return int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1)), h, w
    in_ratio = width / height
    if in_ratio < min(ratio):
        w, h = width, int(round(width / min(ratio)))
    elif in_ratio > max(ratio):
        h, w = height, int(round(height * max(ratio)))
    else:
        h, w = height, width
    return (height - h) // 2, (width - w) // 2, h, w


def shift_scale_rotate(image, label, rng: np.random.Generator, cfg: AugmentConfig):
    """One affine warp about the image centre: rotation U(-15, 15) deg, scale 1 + U(-0.1, 0.1), shift U(-0.4, 0.4)."""
    angle = rng.uniform(-cfg.rotate, cfg.rotate)
    scale = 1.0 + rng.uniform(-cfg.scale, cfg.scale)
    dx, dy = rng.uniform(-cfg.shift, cfg.shift), rng.uniform(-cfg.shift, cfg.shift)
    h, w = label.shape
    matrix = cv2.getRotationMatrix2D((w / 2, h / 2), angle, scale)
    matrix[0, 2] += dx * w
    matrix[1, 2] += dy * h
    border = cv2.BORDER_REFLECT_101
    img = cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=border)
    lab = cv2.warpAffine(label, matrix, (w, h), flags=cv2.INTER_NEAREST, borderMode=border)
    return img, lab


def augment(image, label, size: int, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()):
    """image (H, W, 3) uint8, label (H, W) int -> image (size, size, 3) uint8, label (size, size) int16."""
    fire = rng.uniform(size=5) < np.array([cfg.p_crop, cfg.p_ssr, cfg.p_flip, cfg.p_bright, cfg.p_blur])
    img, lab = resize(image, label, size)
    if fire[0]:
        top, left, h, w = crop_params(rng, size, size, cfg.crop_scale, cfg.crop_ratio)
        img, lab = resize(img[top : top + h, left : left + w], lab[top : top + h, left : left + w], size)
    if fire[1]:
        img, lab = shift_scale_rotate(img, lab, rng, cfg)
    if fire[2]:
        img, lab = img[:, ::-1], lab[:, ::-1]
    if fire[3]:
        factor = rng.uniform(max(0.0, 1.0 - cfg.brightness), 1.0 + cfg.brightness)
        lut = np.clip(np.arange(256) * factor, 0, 255).astype(np.uint8)  # albumentations' uint8 brightness
        img = lut[img]
    if fire[4]:
        k = 2 * int(rng.integers(cfg.blur_kernel[0] // 2, cfg.blur_kernel[1] // 2 + 1)) + 1  # odd 3..41
        img = cv2.GaussianBlur(np.ascontiguousarray(img), (k, k), 0)
    return np.ascontiguousarray(img), np.ascontiguousarray(lab)


def targets(label, size: int, patch: int = 8) -> np.ndarray:
    """(size, size) or any (H, W) label -> (size/8, size/8) int32: nearest-neighbour, patch centres."""
    n = size // patch
    return cv2.resize(label.astype(np.int16), (n, n), interpolation=cv2.INTER_NEAREST_EXACT).astype(np.int32)
