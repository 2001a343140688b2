"""Pixel normalisation DINO was trained with: RGB in [0, 1], then ImageNet mean/std per channel."""

from __future__ import annotations

import numpy as np

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def normalize_uint8(rgb):
    """uint8 RGB (..., H, W, 3) -> float32 normalised; works on numpy and jax arrays alike."""
    x = rgb.astype(np.float32) / np.float32(255.0)
    return (x - IMAGENET_MEAN) / IMAGENET_STD
