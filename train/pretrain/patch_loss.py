"""iBOT's masked patch loss (bytedance/ibot main_ibot.py iBOTLoss, the `loss2` term): self-distillation of the
teacher's patch tokens into the student's at the positions the student saw masked.

    student_patch (2B, N, K)   the student's head outputs on the patch tokens of its (masked) global crops,
                               crop-major like train/pretrain/dino_loss.py: crop 0 of every image, then crop 1
    teacher_patch (2B, N, K)   the teacher's on the same crops unmasked
    masks         (2B, N)      bool, True where the student's patch embedding was replaced by the mask embedding
    q = softmax((teacher_patch - center_patch) / teacher_temp)   (no gradient through the teacher)
    per crop c: l_c = sum over masked n of sum_k -q[c, n, k] log p[c, n, k] / max(#masked in c, 1)
                with p = softmax(student_patch / student_temp)
    loss = mean over the 2B crops of l_c   (a crop with no mask adds 0 and still counts, as in iBOT)

Only same-view pairs: the student's crop v against the teacher's crop v, the pairs DINO's CLS loss leaves out. The
patch centre moves like DINO's: center_patch * 0.9 + (mean over crops of the mean over patches) * 0.1.
iBOT's ViT-S/16 recipe shares the DINO head between the CLS and the patch tokens (`--shared_head true`) and uses
the same teacher temperature schedule for both; so does train/pretrain/dino_step.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from train.pretrain.dino_loss import CENTER_MOMENTUM, STUDENT_TEMP, teacher_probs


def patch_loss(student_patch, teacher_patch, center_patch, teacher_temp, masks, student_temp: float = STUDENT_TEMP):
    """The scalar loss (module docstring); shapes (2B, N, K), (2B, N, K), (1, 1, K), (2B, N)."""
    q = teacher_probs(teacher_patch, center_patch, teacher_temp)  # (2B, N, K)
    log_p = jax.nn.log_softmax(student_patch / student_temp, axis=-1)
    # HIGHEST: a float32 sum on every backend, as in dino_loss
    cross = -jnp.einsum("cnk,cnk->cn", q, log_p, precision=jax.lax.Precision.HIGHEST)  # (2B, N)
    m = masks.astype(cross.dtype)
    per_crop = jnp.sum(cross * m, axis=-1) / jnp.maximum(jnp.sum(m, axis=-1), 1.0)  # (2B,)
    return jnp.mean(per_crop)


def update_patch_center(center_patch, teacher_patch, momentum: float = CENTER_MOMENTUM):
    """(1, 1, K) centre after one batch: every crop's mean over its patches, averaged over the crops."""
    batch_center = jnp.sum(jnp.mean(teacher_patch, axis=1), axis=0)[None, None] / teacher_patch.shape[0]
    return center_patch * momentum + batch_center * (1 - momentum)
