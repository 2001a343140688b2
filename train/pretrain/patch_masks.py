"""iBOT's masks for masked patch prediction (bytedance/ibot loader.py ImageFolderMask, pred_shape "block").

    masks(rng, n, grid, config) -> (n, gh, gw) bool, True = the student sees the mask embedding there

Each crop is masked with probability `prob`, else not at all (iBOT's `--pred_ratio 0 0.3 --pred_ratio_var 0 0.2`
for ViT-S: a random choice between ratio 0 and ratio U(0.1, 0.5)). A masked crop's target is ratio * gh * gw
patches, covered by rectangles as BEiT does it: each has an area U(low, remaining) with low = (min(gh, gw) // 3)^2
(the remaining count itself once it is below low),
a log-uniform aspect ratio in (0.3, 1 / 0.3), a random position, and is kept only when it adds at least one new
patch and no more than remain; 10 attempts per rectangle, and the masking stops early when none of them fits.

Randomness is an explicit `np.random.Generator`; the pretraining draws the masks of image k from the same
sample_rng(seed, epoch, k) as its crops (after them), so masks too are the same whatever the workers or a resume.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

ASPECT = (0.3, 1 / 0.3)  # iBOT's pred_aspect_ratio
ATTEMPTS = 10  # per rectangle, BEiT's masking generator


@dataclasses.dataclass(frozen=True)
class MaskConfig:
    prob: float = 0.5  # share of global crops that are masked at all
    ratio: tuple[float, float] = (0.1, 0.5)  # masked share of a masked crop's patches, uniform in this range

    def __post_init__(self):
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"mask probability must be in [0, 1], got {self.prob}")
        lo, hi = self.ratio
        if not 0.0 < lo <= hi < 1.0:
            raise ValueError(f"mask ratio range must satisfy 0 < low <= high < 1, got {self.ratio}")


def block_mask(rng: np.random.Generator, grid: tuple[int, int], target: float) -> np.ndarray:
    """(gh, gw) bool with about `target` patches masked in rectangles (module docstring); never more."""
    gh, gw = grid
    mask = np.zeros(grid, bool)
    low = (min(gh, gw) // 3) ** 2
    count = 0
    log_aspect = (math.log(ASPECT[0]), math.log(ASPECT[1]))
    while count < target:
        remain = target - count
        added = 0
        for _ in range(ATTEMPTS):
            area = rng.uniform(low, remain) if remain > low else remain
            aspect = math.exp(rng.uniform(*log_aspect))
            h, w = int(round(math.sqrt(area * aspect))), int(round(math.sqrt(area / aspect)))
            if not (0 < h < gh and 0 < w < gw):
                continue
            top, left = int(rng.integers(0, gh - h + 1)), int(rng.integers(0, gw - w + 1))
            new = h * w - int(mask[top:top + h, left:left + w].sum())
            if 0 < new <= remain:
                mask[top:top + h, left:left + w] = True
                added = new
                break
        if added == 0:
            break
        count += added
    return mask


def masks(rng: np.random.Generator, n: int, grid: tuple[int, int], config: MaskConfig) -> np.ndarray:
    """(n, gh, gw) bool: the masks of n crops of one image."""
    out = np.zeros((n, *grid), bool)
    for i in range(n):
        if rng.random() < config.prob:
            ratio = rng.uniform(*config.ratio)
            out[i] = block_mask(rng, grid, ratio * grid[0] * grid[1])
    return out
