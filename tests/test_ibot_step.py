"""The iBOT step (DINO + masked patch self-distillation) against a PyTorch reference written from bytedance/ibot,
the patch loss by hand, and the block masks."""

import jax
import numpy as np
import pytest
from conftest import PARITY

from train.pretrain import dino_step
from train.pretrain import patch_loss
from train.pretrain import patch_masks
from vitjax import dino_head, preprocess, vit

VIT = vit.ViTConfig(depth=1, dim=48, num_heads=3, mlp_dim=96, pos_grid=4)  # 32 px global crops = the 4x4 grid
HEAD = dino_head.DINOHeadConfig(in_dim=48, out_dim=64, hidden_dim=32, bottleneck_dim=16)
LAMBDA2 = 0.7  # not 1: the weight must really scale the term
MODEL = dino_step.DinoModel(VIT, HEAD, drop_path_rate=0.0, patch_loss_weight=LAMBDA2)
B, L, G, S = 2, 2, 32, 16
HYPER = {"lr": 1e-3, "weight_decay": 0.04, "momentum": 0.996, "teacher_temp": 0.04}


def _batch(seed=0):
    rng = np.random.default_rng(seed)
    masks = np.zeros((B, 2, 4, 4), bool)
    masks[0, 0, 1:3, 0:3] = True  # 6 patches of image 0's first view
    masks[1, 1, 2, :] = True      # 4 of image 1's second view; the other two crops unmasked
    return (rng.integers(0, 256, (B, 2, G, G, 3), dtype=np.uint8),
            rng.integers(0, 256, (B, L, S, S, 3), dtype=np.uint8), masks)


def _nchw(a):
    import torch

    return torch.from_numpy(np.asarray(preprocess.normalize_uint8(a))).permute(0, 3, 1, 2).contiguous()


def _ours(student):
    from convert import dino_export

    sd = {k: v.detach().numpy().copy() for k, v in student.state_dict().items()}
    masked = sd.pop("backbone.masked_embed")
    return dino_export.model_from_dino(sd, VIT, HEAD) | {dino_step.MASKED_EMBED: masked}


def test_one_ibot_step_matches_pytorch():
    torch = pytest.importorskip("torch")
    from convert import dino_export
    from convert import torch_dino_reference as ref

    student_t, teacher_t = ref.tiny_ibot_models(seed=1)
    loss_t = ref.IBOTLoss(HEAD.out_dim, 2 + L, [0.04, 0.04], lambda2=LAMBDA2)
    opt = torch.optim.AdamW(ref.params_groups(student_t))
    global_crops, local_crops, masks = _batch(0)
    crops = [_nchw(global_crops[:, i]) for i in range(2)] + [_nchw(local_crops[:, i]) for i in range(L)]
    masks_t = [torch.from_numpy(masks[:, i].copy()) for i in range(2)]
    state = dino_step.init_state(_ours(student_t), MODEL)
    assert dino_step.MASKED_EMBED not in state["teacher"]  # iBOT's teacher has none
    grads = {}
    loss_ref, cls_ref, patch_ref = ref.ibot_step(student_t, teacher_t, loss_t, opt, crops, masks_t, 1, HYPER["lr"],
                                                 HYPER["weight_decay"], HYPER["momentum"], grads=grads)
    step = dino_step.make_dino_step(MODEL)
    state, out = step(state, global_crops, local_crops, dino_step.hyper_arrays(
        HYPER | {"freeze_last_layer": False}, jax.random.key(0)), masks=masks)
    state = jax.device_get(state)
    for ours, theirs in ((out["loss"], loss_ref), (out["cls_loss"], cls_ref), (out["patch_loss"], patch_ref)):
        assert abs(float(ours) - theirs) / theirs < 1e-6
    assert float(out["loss"]) == pytest.approx(float(out["cls_loss"]) + LAMBDA2 * float(out["patch_loss"]), rel=1e-6)
    ours_sd = dino_export.model_to_dino(dino_step.networks(state["student"]))
    ours_sd["backbone.masked_embed"] = state["student"][dino_step.MASKED_EMBED]
    theirs_sd = {k: v.detach().numpy() for k, v in student_t.state_dict().items()}
    assert set(ours_sd) == set(theirs_sd)
    compared = total = 0
    diff = 0.0
    for name, g in grads.items():  # as in test_dino_step: elements whose gradient is not float noise
        ok = np.abs(g) >= 1e-7
        compared, total = compared + int(ok.sum()), total + g.size
        diff = max(diff, float(np.abs(ours_sd[name] - theirs_sd[name])[ok].max(initial=0.0)))
    assert compared > 0.98 * total and diff < 1e-5
    assert np.abs(grads["backbone.masked_embed"]).max() > 1e-4  # the mask embedding is really trained
    teacher_theirs = {k: v.numpy() for k, v in teacher_t.state_dict().items()}
    teacher_ours = dino_export.model_to_dino(state["teacher"])
    assert set(teacher_ours) == set(teacher_theirs)
    for name, value in teacher_theirs.items():
        np.testing.assert_allclose(teacher_ours[name], value, rtol=3e-7, atol=1e-7, err_msg=name)
    np.testing.assert_allclose(state["center"], loss_t.center.numpy(), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(state["center_patch"], loss_t.center2.numpy(), rtol=1e-6, atol=1e-8)
    assert float(np.abs(state["center_patch"]).max()) > 1e-3
    PARITY["ibot step: loss rel"] = abs(float(out["loss"]) - loss_ref) / loss_ref
    PARITY["ibot step: updated student"] = diff
    PARITY["ibot step: patch centre"] = float(np.abs(state["center_patch"] - loss_t.center2.numpy()).max())


def test_step_refuses_masks_that_do_not_fit_the_model():
    g, l, masks = _batch(1)
    params = dino_step.init_params(jax.random.key(0), MODEL)
    hyper = dino_step.hyper_arrays(HYPER | {"freeze_last_layer": False}, jax.random.key(0))
    with pytest.raises(ValueError, match="masks are given exactly when the model has a patch loss"):
        dino_step.make_dino_step(MODEL)(dino_step.init_state(params, MODEL), g, l, hyper)
    dino = dino_step.DinoModel(VIT, HEAD, drop_path_rate=0.0)
    assert dino_step.MASKED_EMBED not in dino_step.init_params(jax.random.key(0), dino)
    with pytest.raises(ValueError, match="masks are given exactly"):
        dino_step.make_dino_step(dino)(dino_step.init_state(dino_step.init_params(jax.random.key(0), dino), dino),
                                       g, l, hyper, masks=masks)


def test_patch_loss_by_hand():
    rng = np.random.default_rng(0)
    c, n, k = 4, 5, 6
    student = rng.normal(size=(c, n, k)).astype(np.float32)
    teacher = rng.normal(size=(c, n, k)).astype(np.float32)
    center = (0.1 * rng.normal(size=(1, 1, k))).astype(np.float32)
    masks = np.zeros((c, n), bool)
    masks[0, [1, 3]] = True
    masks[2, :] = True  # crops 1 and 3 unmasked: they add 0 and still count in the mean
    q = np.exp((teacher - center) / 0.04)
    q /= q.sum(-1, keepdims=True)
    s = student / 0.1
    log_p = s - np.log(np.exp(s).sum(-1, keepdims=True))
    cross = np.sum(-q * log_p, -1)
    expected = (cross[0, [1, 3]].mean() + cross[2].mean()) / 4
    assert float(patch_loss.patch_loss(student, teacher, center, 0.04, masks)) == pytest.approx(expected, rel=1e-6)
    grad = np.asarray(jax.grad(lambda x: patch_loss.patch_loss(x, teacher, center, 0.04, masks))(student))
    assert np.all(grad[~masks] == 0) and np.all(np.abs(grad[masks]).sum(-1) > 0)  # only masked patches learn
    new = patch_loss.update_patch_center(center, teacher)
    np.testing.assert_allclose(new, center * 0.9 + 0.1 * teacher.mean(axis=(0, 1), keepdims=True), rtol=1e-6)


def test_block_masks():
    cfg = patch_masks.MaskConfig(prob=1.0, ratio=(0.1, 0.5))
    grid = (12, 16)
    a = patch_masks.masks(np.random.default_rng([3, 1, 7]), 40, grid, cfg)
    b = patch_masks.masks(np.random.default_rng([3, 1, 7]), 40, grid, cfg)
    np.testing.assert_array_equal(a, b)  # a pure function of the generator
    counts = a.reshape(40, -1).sum(1)
    assert counts.min() >= (12 // 3) ** 2 // 2 and counts.max() <= 0.5 * 12 * 16  # never above the target
    assert counts.mean() > 0.2 * 12 * 16  # and close to it: U(0.1, 0.5) averages 0.3
    # blocks, not salt and pepper: most masked patches have a masked 4-neighbour
    nb = np.zeros_like(a)
    nb[:, 1:] |= a[:, :-1]; nb[:, :-1] |= a[:, 1:]; nb[:, :, 1:] |= a[:, :, :-1]; nb[:, :, :-1] |= a[:, :, 1:]
    assert (a & nb).sum() > 0.9 * a.sum()
    none = patch_masks.masks(np.random.default_rng(0), 20, grid, patch_masks.MaskConfig(prob=0.0))
    assert not none.any()
    half = patch_masks.masks(np.random.default_rng(0), 400, grid, patch_masks.MaskConfig(prob=0.5))
    assert 150 < half.reshape(400, -1).any(1).sum() < 250
    with pytest.raises(ValueError, match=r"mask ratio range must satisfy 0 < low <= high < 1, got \(0.5, 0.2\)"):
        patch_masks.MaskConfig(ratio=(0.5, 0.2))
    with pytest.raises(ValueError, match=r"mask probability must be in \[0, 1\], got 1.5"):
        patch_masks.MaskConfig(prob=1.5)
