"""The DINO step against a PyTorch reference written from the official code, the loss's pairs, the schedules,
gradient clipping, the first epoch's frozen last layer, bf16, and two fake devices against one."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import PARITY

from train.pretrain import dino_loss
from train.pretrain import schedules as dino_schedules
from train.pretrain import dino_step
from vitjax import dino_head, preprocess, vit

VIT = vit.ViTConfig(depth=1, dim=48, num_heads=3, mlp_dim=96, pos_grid=4)  # 32 px global crops = the 4x4 grid
HEAD = dino_head.DINOHeadConfig(in_dim=48, out_dim=64, hidden_dim=32, bottleneck_dim=16)
MODEL = dino_step.DinoModel(VIT, HEAD, drop_path_rate=0.0)  # drop path draws masks torch cannot share
B, L, G, S = 2, 2, 32, 16  # batch, local crops, global and local crop sizes (local: pos_embed interpolated)
STEP = dino_step.make_dino_step(MODEL)  # one compiled step for the tests that share its shapes
HYPER = {"lr": 1e-3, "weight_decay": 0.04, "momentum": 0.996, "teacher_temp": 0.04}


def _crops(seed=0):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 256, (B, 2, G, G, 3), dtype=np.uint8),
            rng.integers(0, 256, (B, L, S, S, 3), dtype=np.uint8))


def _torch_crops(global_crops, local_crops):
    import torch

    def nchw(a):
        return torch.from_numpy(np.asarray(preprocess.normalize_uint8(a))).permute(0, 3, 1, 2).contiguous()

    return [nchw(global_crops[:, i]) for i in range(2)] + [nchw(local_crops[:, i]) for i in range(L)]


def _ours(module):
    from convert import dino_export

    sd = {k: v.detach().numpy().copy() for k, v in module.state_dict().items()}
    return dino_export.model_from_dino(sd, VIT, HEAD)


@pytest.fixture()
def reference():
    torch = pytest.importorskip("torch")
    from convert import torch_dino_reference as ref

    student, teacher = ref.tiny_models(seed=1)
    loss = ref.DINOLoss(HEAD.out_dim, 2 + L, [0.04, 0.04])
    opt = torch.optim.AdamW(ref.params_groups(student))
    return ref, student, teacher, loss, opt


def _hyper(epoch, key=0):
    return dino_step.hyper_arrays(HYPER | {"freeze_last_layer": epoch < 1}, jax.random.key(key))


def _max_diff(a, b):
    return max(float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in
               zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_one_step_matches_pytorch(reference):
    ref, student_t, teacher_t, loss_t, opt = reference
    global_crops, local_crops = _crops(0)
    state = dino_step.init_state(_ours(student_t), MODEL)
    teacher0 = jax.device_get(state["teacher"])
    grads = {}
    loss_ref = ref.dino_step(student_t, teacher_t, loss_t, opt, _torch_crops(global_crops, local_crops), 1,
                             HYPER["lr"], HYPER["weight_decay"], HYPER["momentum"], grads=grads)
    state, out = STEP(state, global_crops, local_crops, _hyper(1))
    state = jax.device_get(state)
    rel = abs(float(out["loss"]) - loss_ref) / loss_ref
    assert rel < 1e-6
    # Adam's first step moves an element by ~lr * g / (|g| + eps): where the true gradient is 0 (the key bias:
    # softmax ignores a per-row constant) g is float noise ~ eps in both frameworks and so is the move. Every
    # element with |g| >= 1e-7 is compared; that must be nearly all of them.
    from convert import dino_export

    ours = dino_export.model_to_dino(state["student"])
    theirs = {k: v.detach().numpy() for k, v in student_t.state_dict().items()}
    compared = total = 0
    diff = 0.0
    for name, g in grads.items():
        ok = np.abs(g) >= 1e-7
        compared, total = compared + int(ok.sum()), total + g.size
        diff = max(diff, float(np.abs(ours[name] - theirs[name])[ok].max(initial=0.0)))
    assert compared > 0.98 * total
    assert diff < 1e-5
    assert _max_diff(ours, {k: theirs[k] for k in ours}) < 1e-4  # everything, noise-driven moves included
    moved = float(np.abs(ours["backbone.blocks.0.mlp.fc1.weight"] - dino_export.model_to_dino(teacher0)[
        "backbone.blocks.0.mlp.fc1.weight"]).max())
    assert moved > 5e-4  # a step of lr 1e-3 really happened
    # teacher: the EMA of the updated student, to float32 rounding (and so torch's within (1 - m) * 1e-5)
    m = np.float32(HYPER["momentum"])
    for t, t0, s in zip(jax.tree.leaves(state["teacher"]), jax.tree.leaves(teacher0), jax.tree.leaves(state["student"])):
        np.testing.assert_allclose(t, t0 * m + s * np.float32(1 - HYPER["momentum"]), rtol=2e-7, atol=1e-9)
    teacher_theirs = {k: v.numpy() for k, v in teacher_t.state_dict().items()}
    teacher_ours = dino_export.model_to_dino(state["teacher"])
    for name, value in teacher_theirs.items():
        np.testing.assert_allclose(teacher_ours[name], value, rtol=3e-7, atol=1e-7, err_msg=name)
    np.testing.assert_allclose(state["center"], loss_t.center.numpy(), rtol=1e-6, atol=1e-8)
    assert float(np.abs(state["center"]).max()) > 1e-3  # the centre really moved
    PARITY["dino step: loss rel"] = rel
    PARITY["dino step: updated student"] = diff
    PARITY["dino step: teacher EMA"] = _max_diff(teacher_ours, {k: teacher_theirs[k] for k in teacher_ours})
    PARITY["dino step: centre"] = float(np.abs(state["center"] - loss_t.center.numpy()).max())


def test_last_layer_frozen_in_the_first_epoch(reference):
    """Epoch 0: the last layer is not moved (nor decayed); epoch 1: it starts its own AdamW from step 1, as torch
    does for a tensor whose gradient was None until then."""
    ref, student_t, teacher_t, loss_t, opt = reference
    state = dino_step.init_state(_ours(student_t), MODEL)
    last0 = jax.device_get(state["student"]["head"]["last_layer"])
    losses = []
    for epoch, seed in ((0, 1), (1, 2)):
        global_crops, local_crops = _crops(seed)
        losses.append(ref.dino_step(student_t, teacher_t, loss_t, opt, _torch_crops(global_crops, local_crops),
                                    epoch, HYPER["lr"], HYPER["weight_decay"], HYPER["momentum"]))
        state, out = STEP(state, global_crops, local_crops, _hyper(epoch))
        assert abs(float(out["loss"]) - losses[-1]) < 1e-6 * losses[-1]
        if epoch == 0:
            frozen = jax.device_get(state["student"]["head"]["last_layer"])
            np.testing.assert_array_equal(frozen["weight_v"], last0["weight_v"])
            assert int(state["opt"]["last"].count) == 0 and int(state["opt"]["body"].count) == 1
    last = jax.device_get(state["student"]["head"]["last_layer"])
    theirs = student_t.head.last_layer
    assert float(np.abs(last["weight_v"] - last0["weight_v"]).max()) > 5e-4  # epoch 1 moved it
    np.testing.assert_allclose(last["weight_v"], theirs.weight_v.detach().numpy(), atol=1e-5, rtol=0)
    np.testing.assert_array_equal(last["weight_g"], 1.0)  # norm_last_layer: never trained
    np.testing.assert_array_equal(theirs.weight_g.detach().numpy(), 1.0)


def test_loss_pairs_skip_same_view():
    assert dino_loss.pairs(4) == [(0, 1), (0, 2), (0, 3), (1, 0), (1, 2), (1, 3)]
    assert len(dino_loss.pairs(10)) == 2 * 10 - 2
    rng = np.random.default_rng(0)
    b, k, n = 3, 5, 4
    student = rng.normal(size=(n * b, k)).astype(np.float32)
    teacher = rng.normal(size=(2 * b, k)).astype(np.float32)
    center = rng.normal(size=(1, k)).astype(np.float32) * 0.1
    # by hand: the official double loop
    q = np.exp((teacher - center) / 0.04)
    q = (q / q.sum(-1, keepdims=True)).reshape(2, b, k)
    s = student / 0.1
    log_p = (s - np.log(np.exp(s).sum(-1, keepdims=True))).reshape(n, b, k)
    terms = [np.mean(np.sum(-q[i] * log_p[v], -1)) for i in range(2) for v in range(n) if v != i]
    assert float(dino_loss.dino_loss(student, teacher, center, 0.04, n)) == pytest.approx(np.mean(terms), rel=1e-6)
    # the student's view 0 is compared with teacher view 1 only: teacher view 0 does not reach its gradient
    grad = jax.grad(lambda st, te: dino_loss.dino_loss(st, te, center, 0.04, n))
    other = teacher.copy()
    other[:b] = rng.normal(size=(b, k))
    np.testing.assert_array_equal(np.asarray(grad(student, teacher))[:b], np.asarray(grad(student, other))[:b])
    assert not np.allclose(np.asarray(grad(student, teacher))[b:], np.asarray(grad(student, other))[b:])


def test_center_update():
    teacher = np.arange(12, dtype=np.float32).reshape(4, 3)
    center = np.ones((1, 3), np.float32)
    np.testing.assert_allclose(dino_loss.update_center(center, teacher), 0.9 + 0.1 * teacher.mean(0, keepdims=True),
                               rtol=1e-7)


def test_schedules_against_hand_values():
    np.testing.assert_allclose(dino_schedules.cosine_scheduler(1.0, 0.0, 2, 2, warmup_epochs=1), [0, 1, 1, 0.5])
    np.testing.assert_allclose(dino_schedules.cosine_scheduler(0.996, 1.0, 1, 4),
                               [0.996, 1 - 0.002 * (1 + np.cos(np.pi / 4)), 0.998, 1 - 0.002 * (1 + np.cos(3 * np.pi / 4))])
    np.testing.assert_allclose(dino_schedules.teacher_temp_per_epoch(0.04, 0.07, 3, 5), [0.04, 0.055, 0.07, 0.07, 0.07])
    with pytest.raises(ValueError, match="does not fit"):
        dino_schedules.cosine_scheduler(1.0, 0.0, 2, 3, warmup_epochs=3)

    class Cfg:  # main_dino.py's defaults, 4 epochs of 3 iterations, total batch 512
        epochs, lr, min_lr, warmup_epochs = 4, 0.0005, 1e-6, 1
        weight_decay, weight_decay_end, momentum_teacher = 0.04, 0.4, 0.996
        warmup_teacher_temp, teacher_temp, warmup_teacher_temp_epochs, freeze_last_layer = 0.04, 0.07, 2, 1

    s = dino_schedules.schedules(Cfg, niter_per_ep=3, total_batch=512)
    assert len(s) == 12
    np.testing.assert_allclose(s.lr[:3], [0, 0.0005, 0.001])  # warm-up to lr * 512 / 256
    assert s.lr[3] == pytest.approx(0.001) and s.lr[-1] == pytest.approx(1e-6 + 0.5 * (0.001 - 1e-6) * (1 + np.cos(np.pi * 8 / 9)))
    assert s.weight_decay[0] == pytest.approx(0.04) and s.momentum[0] == pytest.approx(0.996)
    np.testing.assert_allclose(s.teacher_temp, [0.04] * 3 + [0.07] * 9)
    assert s.freeze_last_layer.tolist() == [True] * 3 + [False] * 9
    assert s.at(4) == {"lr": s.lr[4], "weight_decay": s.weight_decay[4], "momentum": s.momentum[4],
                       "teacher_temp": 0.07, "freeze_last_layer": False}


def test_clip_gradients_per_tensor():
    out = dino_step.clip_gradients({"a": np.array([3.0, 4.0], np.float32), "b": np.array([0.3, 0.4], np.float32)}, 1.0)
    np.testing.assert_allclose(out["a"], np.array([3.0, 4.0]) / (5 + 1e-6), rtol=1e-7)
    np.testing.assert_array_equal(out["b"], np.array([0.3, 0.4], np.float32))  # norm 0.5 < 1: untouched


def test_bf16_step_stays_close_to_float32():
    from vitjax.execution import Execution

    params = dino_step.init_params(jax.random.key(0), MODEL)
    global_crops, local_crops = _crops(3)
    losses = []
    for step in (STEP, dino_step.make_dino_step(MODEL, execution=Execution(compute_dtype="bfloat16"))):
        state, out = step(dino_step.init_state(jax.tree.map(np.array, params), MODEL), global_crops, local_crops,
                          _hyper(1))
        assert all(np.isfinite(x).all() for x in jax.tree.leaves(jax.device_get(state)))
        losses.append(float(out["loss"]))
    assert losses[1] == pytest.approx(losses[0], rel=2e-2)
    PARITY["dino step: bf16 vs float32, loss rel"] = abs(losses[1] - losses[0]) / losses[0]


TWO_DEVICES = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from train.pretrain import dino_step
    from train.steps import Placement
    from vitjax import dino_head, vit
    assert len(jax.devices()) == 2
    patch_weight = float(sys.argv[1])  # > 0: iBOT's step, masks sharded with the crops
    model = dino_step.DinoModel(vit.ViTConfig(depth=2, dim=48, num_heads=3, mlp_dim=96, pos_grid=4),
                                dino_head.DINOHeadConfig(in_dim=48, out_dim=64, hidden_dim=32, bottleneck_dim=16), 0.1,
                                patch_weight)
    params = dino_step.init_params(jax.random.key(0), model)
    rng = np.random.default_rng(0)
    out = {}
    for name, place in (("one", Placement(None)), ("two", Placement.create(batch_size=4))):
        state = place.state(dino_step.init_state(jax.tree.map(np.array, params), model))
        step = dino_step.make_dino_step(model)
        losses = []
        for it in range(2):
            rng = np.random.default_rng(it)
            g = rng.integers(0, 256, (4, 2, 32, 32, 3), dtype=np.uint8)
            l = rng.integers(0, 256, (4, 3, 16, 16, 3), dtype=np.uint8)
            hyper = dino_step.hyper_arrays({"lr": 1e-3, "weight_decay": 0.04, "momentum": 0.996,
                                            "teacher_temp": 0.04, "freeze_last_layer": it == 0},
                                           jax.random.fold_in(jax.random.key(1), it))
            masks = rng.random((4, 2, 4, 4)) < 0.4
            batch = place.batch(g, l, masks) if patch_weight else place.batch(g, l)
            state, m = step(state, *batch[:2], hyper, *batch[2:])
            losses.append(float(m["loss"]))
        host = jax.device_get(state)
        flat = lambda tree: np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)]).tolist()  # noqa: E731
        out[name] = {"losses": losses, "student": flat(host["student"]), "teacher": flat(host["teacher"]),
                     "center": np.asarray(host.get("center_patch", host["center"])).ravel().tolist(),
                     "devices": len(batch[0].sharding.device_set)}
    json.dump(out, sys.stdout)
""")


@pytest.mark.parametrize("patch_weight", [0.0, 1.0], ids=["dino", "ibot"])
def test_two_fake_devices_equal_one(patch_weight):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", TWO_DEVICES, str(patch_weight)], env=env, capture_output=True,
                          text=True, cwd=Path(__file__).resolve().parents[1], timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    one, two = out["one"], out["two"]
    assert one["devices"] == 1 and two["devices"] == 2  # really sharded over both devices
    np.testing.assert_allclose(two["losses"], one["losses"], rtol=1e-6)
    np.testing.assert_allclose(two["center"], one["center"], rtol=1e-5, atol=1e-8)
    # The gradients' all-reduce sums in another order. Where a true gradient is 0 (the key bias), float noise
    # drives Adam's first steps by up to ~lr each, in either framework and so in either layout; the rest must agree.
    for part in ("student", "teacher"):
        diff = np.abs(np.asarray(two[part]) - np.asarray(one[part]))
        assert np.mean(diff < 1e-6) > 0.99 and diff.max() < 2 * 2e-3, (part, diff.max())
    name = "ibot" if patch_weight else "dino"
    PARITY[f"{name} step: 2 devices vs 1, loss rel"] = max(abs(a - b) / b for a, b in zip(two["losses"], one["losses"]))
