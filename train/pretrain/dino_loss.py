"""DINO's loss (main_dino.py DINOLoss): cross-entropy from the teacher's centred, sharpened softmax to the student's.

    student_out (n_crops * B, K)   the student's head outputs, crop-major: crop 0 of every image, then crop 1, ...
                                   (the 2 global crops first, then the local ones, as MultiCropWrapper orders them)
    teacher_out (2 * B, K)         the teacher's outputs on the 2 global crops, same order
    q = softmax((teacher_out - center) / teacher_temp)       (no gradient through the teacher)
    loss = mean over the pairs (teacher view i, student view v != i) of mean_b sum_k -q[i, b, k] log p[v, b, k]
           with p = softmax(student_out / student_temp)

The pairs: each of the 2 global views of the teacher against every student view but itself, 2 * n_crops - 2 of
them. The centre is then moved towards the teacher's batch mean: center * 0.9 + mean(teacher_out) * 0.1; the mean
is over the whole (global) batch, which DINO gets by an all_reduce over its GPUs and jit gets by the sum over a
batch sharded across devices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

N_GLOBAL = 2  # DINO's two global views: the teacher sees only these
STUDENT_TEMP = 0.1
CENTER_MOMENTUM = 0.9


def pairs(n_crops: int) -> list[tuple[int, int]]:
    """(teacher view, student view) of every loss term: every global view against every other view."""
    return [(i, v) for i in range(N_GLOBAL) for v in range(n_crops) if v != i]


def pair_mask(n_crops: int) -> np.ndarray:
    """(2, n_crops) float32, 1 where (teacher view i, student view v) is a loss term."""
    mask = np.zeros((N_GLOBAL, n_crops), np.float32)
    for i, v in pairs(n_crops):
        mask[i, v] = 1.0
    return mask


def teacher_probs(teacher_out, center, teacher_temp):
    """(2B, K) -> (2B, K) centred, sharpened softmax, gradient stopped."""
    return jax.lax.stop_gradient(jax.nn.softmax((teacher_out - center) / teacher_temp, axis=-1))


def dino_loss(student_out, teacher_out, center, teacher_temp, n_crops: int, student_temp: float = STUDENT_TEMP):
    """The scalar loss (module docstring); shapes (n_crops * B, K), (2B, K), (1, K)."""
    k = student_out.shape[-1]
    b = teacher_out.shape[0] // N_GLOBAL
    log_p = jax.nn.log_softmax(student_out / student_temp, axis=-1).reshape(n_crops, b, k)  # (V, B, K)
    q = teacher_probs(teacher_out, center, teacher_temp).reshape(N_GLOBAL, b, k)  # (2, B, K)
    # cross[i, v] = mean_b sum_k -q[i, b, k] log_p[v, b, k]; HIGHEST: a float32 sum on every backend
    cross = -jnp.einsum("ibk,vbk->iv", q, log_p, precision=jax.lax.Precision.HIGHEST) / b  # (2, V)
    mask = pair_mask(n_crops)
    return jnp.sum(cross * mask) / mask.sum()


def update_center(center, teacher_out, momentum: float = CENTER_MOMENTUM):
    """(1, K) centre after one batch: center * m + batch mean * (1 - m) (DINOLoss.update_center)."""
    batch_center = jnp.sum(teacher_out, axis=0, keepdims=True) / teacher_out.shape[0]
    return center * momentum + batch_center * (1 - momentum)
