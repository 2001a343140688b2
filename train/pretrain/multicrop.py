"""DINO's multi-crop augmentation (main_dino.py DataAugmentationDINO) in OpenCV/numpy, on uint8 RGB frames.

    global crop 1   RandomResizedCrop(G, scale (0.4, 1)) -> flip & colour -> GaussianBlur(p 1.0)
    global crop 2   RandomResizedCrop(G, scale (0.4, 1)) -> flip & colour -> GaussianBlur(p 0.1) -> Solarize(p 0.2)
    local crops     RandomResizedCrop(l, scale (0.05, 0.4)) -> flip & colour -> GaussianBlur(p 0.5), N of them
    flip & colour   HorizontalFlip(p 0.5) -> ColorJitter(brightness 0.4, contrast 0.4, saturation 0.2, hue 0.1,
                    p 0.8; the four in a random order, as torchvision does) -> RandomGrayscale(p 0.2)

DINO's sizes are G = 224, l = 96 and N = 8. RandomResizedCrop is torchvision's (ratio (3/4, 4/3), the crop box of
train/datasets/augment.py's crop_params) with a bicubic resize (cv2.INTER_CUBIC: PIL's bicubic has the same kernel but
antialiases when it shrinks, so the pixels differ slightly). The blur radius (PIL's radius is the Gaussian's sigma)
is U(0.1, 2); solarisation inverts every value >= 128 (PIL ImageOps.solarize). Colour operations follow
torchvision's PIL semantics: brightness scales the image, contrast blends it with its mean grey level,
saturation with its grey image (ITU-R 601-2 luma, PIL's "L"), hue rotates the HSV hue by U(-0.1, 0.1) of a turn;
each result is rounded back to uint8.

Randomness is a pure function of an explicit `np.random.Generator`; `sample_rng(seed, epoch, index)` is the one
for image `index` of epoch `epoch` (train/datasets/loader.py's convention), so an epoch's crops are the same whatever the
number of workers or where a run was resumed.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from train.datasets.augment import crop_params

RRC_RATIO = (3 / 4, 4 / 3)  # torchvision RandomResizedCrop's default aspect-ratio range
LUMA = np.array([0.299, 0.587, 0.114], np.float32)  # PIL's RGB -> L weights


@dataclasses.dataclass(frozen=True)
class MultiCropConfig:
    global_size: int = 224
    local_size: int = 96
    local_crops_number: int = 8
    global_crops_scale: tuple[float, float] = (0.4, 1.0)
    local_crops_scale: tuple[float, float] = (0.05, 0.4)
    p_flip: float = 0.5
    p_jitter: float = 0.8
    jitter: tuple[float, float, float, float] = (0.4, 0.4, 0.2, 0.1)  # brightness, contrast, saturation, hue
    p_grayscale: float = 0.2
    blur: tuple[float, float, float] = (1.0, 0.1, 0.5)  # p of global crop 1, global crop 2, local crops
    blur_radius: tuple[float, float] = (0.1, 2.0)
    p_solarize: float = 0.2  # second global crop only


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(epoch), int(index), 2])  # 2: not train/datasets/loader.py's stream (1)


def _to_uint8(x) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def grayscale(image) -> np.ndarray:
    """(H, W, 3) uint8 -> (H, W) uint8 luma."""
    return _to_uint8(image.astype(np.float32) @ LUMA)


def adjust_brightness(image, factor: float) -> np.ndarray:
    return _to_uint8(image.astype(np.float32) * factor)


def adjust_contrast(image, factor: float) -> np.ndarray:
    mean = float(np.mean(grayscale(image)))  # torchvision: the mean of the grey image
    return _to_uint8(image.astype(np.float32) * factor + mean * (1 - factor))


def adjust_saturation(image, factor: float) -> np.ndarray:
    grey = grayscale(image).astype(np.float32)[..., None]
    return _to_uint8(image.astype(np.float32) * factor + grey * (1 - factor))


def adjust_hue(image, shift: float) -> np.ndarray:
    """Rotate the hue by `shift` turns (|shift| <= 0.5) in 8-bit HSV, as torchvision does with PIL images."""
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV_FULL)  # H in 0..255
    hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(round(shift * 255))) % 256).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)


def solarize(image, threshold: int = 128) -> np.ndarray:
    return np.where(image >= threshold, 255 - image, image).astype(np.uint8)


def gaussian_blur(image, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(np.ascontiguousarray(image), (0, 0), sigmaX=sigma, sigmaY=sigma)


def color_jitter(image, rng: np.random.Generator, strengths) -> np.ndarray:
    """torchvision ColorJitter: the four factors drawn, then applied in a random order; a strength of 0 leaves its
    operation out (torchvision's None), so e.g. hue 0 never round-trips the image through 8-bit HSV."""
    b, c, s, h = strengths
    factors = (rng.uniform(max(0, 1 - b), 1 + b), rng.uniform(max(0, 1 - c), 1 + c),
               rng.uniform(max(0, 1 - s), 1 + s), rng.uniform(-h, h))
    ops = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)
    for k in rng.permutation(4):
        if strengths[k]:
            image = ops[k](image, factors[k])
    return image


def random_resized_crop(image, rng: np.random.Generator, size: int, scale) -> np.ndarray:
    top, left, h, w = crop_params(rng, image.shape[0], image.shape[1], scale, RRC_RATIO)
    return cv2.resize(np.ascontiguousarray(image[top:top + h, left:left + w]), (size, size),
                      interpolation=cv2.INTER_CUBIC)


def _view(image, rng, size, scale, p_blur, p_solarize, cfg: MultiCropConfig) -> np.ndarray:
    x = random_resized_crop(image, rng, size, scale)
    if rng.uniform() < cfg.p_flip:
        x = x[:, ::-1]
    if rng.uniform() < cfg.p_jitter:
        x = color_jitter(x, rng, cfg.jitter)
    if rng.uniform() < cfg.p_grayscale:
        x = np.repeat(grayscale(x)[..., None], 3, axis=-1)
    if rng.uniform() <= p_blur:  # DINO's GaussianBlur: random.random() <= p
        x = gaussian_blur(x, rng.uniform(*cfg.blur_radius))
    if p_solarize and rng.uniform() < p_solarize:
        x = solarize(x)
    return np.ascontiguousarray(x)


def multicrop(image, rng: np.random.Generator, cfg: MultiCropConfig = MultiCropConfig()):
    """(H, W, 3) uint8 RGB -> (global (2, G, G, 3), local (N, l, l, 3)) uint8."""
    p1, p2, p_local = cfg.blur
    views = [_view(image, rng, cfg.global_size, cfg.global_crops_scale, p1, 0.0, cfg),
             _view(image, rng, cfg.global_size, cfg.global_crops_scale, p2, cfg.p_solarize, cfg)]
    local = [_view(image, rng, cfg.local_size, cfg.local_crops_scale, p_local, 0.0, cfg)
             for _ in range(cfg.local_crops_number)]
    empty = np.zeros((0, cfg.local_size, cfg.local_size, 3), np.uint8)
    return np.stack(views), (np.stack(local) if local else empty)


def check_sizes(cfg: MultiCropConfig, patch: int) -> str | None:
    """Why the crop sizes cannot feed a ViT of patch `patch`, or None."""
    for name in ("global_size", "local_size"):
        size = getattr(cfg, name)
        if size < patch or size % patch:
            return f"{name} {size} must be a positive multiple of {patch}"
    for name in ("global_crops_scale", "local_crops_scale"):
        lo, hi = getattr(cfg, name)
        if not 0 < lo <= hi <= 1 or math.isnan(lo):
            return f"{name} {lo} {hi} must satisfy 0 < min <= max <= 1"
    return None
