"""The train step against PyTorch (one head step, one finetune step), frozen backbone, and two fake devices."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PARITY

from convert import dino_names
from train import steps
from vitjax import heads, preprocess, segmenter, vit
from vitjax.execution import Execution

R = 32  # 4x4 patches
C = 7


def _batch(seed=0, b=2):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, size=(b, R, R, 3), dtype=np.uint8)
    labels = rng.integers(-1, C, size=(b, R // 8, R // 8)).astype(np.int32)
    return images, labels


def _torch_loss(ref, head, images, labels):
    import torch

    x = torch.from_numpy(np.asarray(preprocess.normalize_uint8(images))).permute(0, 3, 1, 2).contiguous()
    tokens, _ = ref(x)
    b = images.shape[0]
    feats = tokens[:, 1:].reshape(b, R // 8, R // 8, 384)
    lp = head(feats)  # (B, h, w, C)
    target = torch.from_numpy(labels).long()
    return torch.nn.functional.nll_loss(lp.permute(0, 3, 1, 2).contiguous(), target, ignore_index=-1)


@pytest.fixture()
def setup():
    torch = pytest.importorskip("torch")
    from convert.torch_reference import random_reference

    ref = random_reference(depth=1, seed=3)
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("mlp", C))
    backbone = dino_names.from_dino({k: v.detach().numpy().copy() for k, v in ref.state_dict().items()}, cfg.backbone)
    params = {"backbone": backbone, "head": heads.init(jax.random.key(0), cfg.head)}
    return torch, ref, cfg, params


def _max_diff(jax_tree, torch_named):
    return max(float(np.abs(np.asarray(jax_tree[k]) - v).max()) for k, v in torch_named.items())


def _torch_head(state, head_t):
    """torch's nn.Sequential head (Linear at 0, 2, 4) under our flat names."""
    torch_head = {}
    for i, name in enumerate(sorted(state["params"]["head"], key=int)):
        torch_head[f"{name}.kernel"] = head_t[2 * i].weight.detach().numpy().T
        torch_head[f"{name}.bias"] = head_t[2 * i].bias.detach().numpy()
    return torch_head


def _head_diff(state, head_t):
    """Max abs difference between our updated head and torch's."""
    return _max_diff(vit.flatten(state["params"]["head"]), _torch_head(state, head_t))


def test_head_step_matches_torch_adam(setup):
    torch, ref, cfg, params = setup
    images, labels = _batch(0)
    from convert import torch_reference

    head_t = torch_reference.head_from_params(params["head"])
    for p in ref.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(head_t.parameters(), lr=1e-3)
    loss_t = _torch_loss(ref, head_t, images, labels)
    loss_t.backward()
    grads = {f"{name}.{key}": (layer.weight.grad.numpy().T if key == "kernel" else layer.bias.grad.numpy()).copy()
             for name, layer in zip(sorted(params["head"], key=int), head_t[::2]) for key in ("kernel", "bias")}
    opt.step()

    tx = steps.optimizer("head", params)
    before = jax.tree.map(np.array, params)
    step = steps.make_train_step(cfg, tx, "head")
    state, out = step(steps.init_state(params, tx), jnp.asarray(images), jnp.asarray(labels))
    rel = abs(float(out["loss"]) - loss_t.item()) / loss_t.item()
    # Adam's first step is lr * g / (|g| + eps): where |g| is near eps (1e-8), float32 rounding of g moves it by a
    # sizeable part of lr, so the two frameworks are compared where it is well conditioned, |g| > 100 eps, and
    # elsewhere only held to a step of at most lr.
    ours, theirs = vit.flatten(state["params"]["head"]), _torch_head(state, head_t)
    flat_before = vit.flatten(before["head"])
    steady = {k: np.abs(grads[k]) > 1e-6 for k in theirs}
    diff = max(float(np.abs(np.asarray(ours[k]) - theirs[k])[steady[k]].max(initial=0.0)) for k in theirs)
    step_size = max(float(np.abs(np.asarray(ours[k]) - flat_before[k]).max()) for k in theirs)
    PARITY["train head step: loss rel"] = rel
    PARITY["train head step: updated head params"] = diff
    assert rel < 1e-5 and diff < 1e-6 and step_size <= 1e-3 * (1 + 1e-4)
    assert sum(int(m.sum()) for m in steady.values()) > 0.9 * sum(m.size for m in steady.values())
    moved = float(np.abs(np.asarray(state["params"]["head"]["0"]["kernel"]) - before["head"]["0"]["kernel"]).max())
    assert moved > 5e-4  # an Adam step of lr 1e-3 really happened
    for a, b in zip(jax.tree.leaves(state["params"]["backbone"]), jax.tree.leaves(before["backbone"])):
        np.testing.assert_array_equal(np.asarray(a), b)  # frozen


def test_finetune_step_matches_torch_adamw(setup):
    torch, ref, cfg, params = setup
    images, labels = _batch(1)
    from convert import torch_reference

    head_t = torch_reference.head_from_params(params["head"])
    named = list(ref.named_parameters()) + [(f"head.{n}", p) for n, p in head_t.named_parameters()]
    decay = [p for n, p in named if p.ndim >= 2]  # DINO's get_params_groups rule
    no_decay = [p for n, p in named if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay}, {"params": no_decay, "weight_decay": 0.0}], lr=1e-4,
                            weight_decay=0.01)
    loss_t = _torch_loss(ref, head_t, images, labels)
    loss_t.backward()
    opt.step()

    init = dino_names.to_dino(params["backbone"])  # host copies: the step donates (deletes) its input state
    grads = jax.grad(steps.loss_fn)(params, jnp.asarray(images), jnp.asarray(labels), cfg, False)
    grads = dino_names.to_dino(grads["backbone"])
    diff_g = max(float(np.abs(grads[k] - p.grad.numpy()).max()) for k, p in ref.named_parameters())
    PARITY["train finetune step: backbone gradients"] = diff_g
    assert diff_g < 1e-7
    tx = steps.optimizer("finetune", params)
    step = steps.make_train_step(cfg, tx, "finetune")
    state, out = step(steps.init_state(params, tx), jnp.asarray(images), jnp.asarray(labels))
    rel = abs(float(out["loss"]) - loss_t.item()) / loss_t.item()
    back = dino_names.to_dino(state["params"]["backbone"])
    # Adam's first step moves an element by lr * g / (|g| + eps), whose sensitivity to g is lr * eps / (|g| + eps)^2:
    # where the true gradient is 0 (the key bias, as softmax ignores a per-row constant; pos_embed entries the
    # 4x4 grid does not interpolate from) g is float noise of ~1e-9 ~ eps and the move is noise in both
    # frameworks. Elements with |g| >= 1e-7 (sensitivity <= 100, gradients agree to < 1e-7) are compared to 1e-6.
    conditioned = {k: np.abs(p.grad.numpy()) >= 1e-7 for k, p in ref.named_parameters()}
    assert not conditioned["blocks.0.attn.qkv.bias"][384:768].any()  # the key bias: zero gradient in theory
    rest = [c for k, c in conditioned.items() if k != "pos_embed"]
    assert sum(int(c.sum()) for c in rest) > 0.99 * sum(c.size for c in rest)  # everything else is compared
    moved = {k: np.abs(back[k] - p.detach().numpy()) for k, p in ref.named_parameters()}
    diff_b = max(float(moved[k][conditioned[k]].max(initial=0.0)) for k in moved)
    PARITY["train finetune step: updated backbone params, all elements"] = max(float(m.max()) for m in moved.values())
    diff_h = _head_diff(state, head_t)
    PARITY["train finetune step: loss rel"] = rel
    PARITY["train finetune step: updated backbone params"] = diff_b
    PARITY["train finetune step: updated head params"] = diff_h
    assert rel < 1e-5 and diff_b < 1e-6 and diff_h < 1e-5
    assert float(np.abs(back["blocks.0.attn.qkv.weight"] - init["blocks.0.attn.qkv.weight"]).max()) > 5e-5


@pytest.mark.parametrize("phase", steps.PHASES)
def test_bf16_train_step_keeps_float32_master_weights(setup, phase):
    """compute_dtype bf16: the matmul inputs are bf16 (f32 accumulation), everything the optimiser holds is f32,
    and the step is the f32 step up to bf16 rounding."""
    _, _, cfg, params = setup
    images, labels = map(jnp.asarray, _batch(2))
    out = {}
    for dtype in (None, "bfloat16"):
        tx = steps.optimizer(phase, params)
        step = steps.make_train_step(cfg, tx, phase, Execution(compute_dtype=dtype))
        state, m = step(steps.init_state(jax.tree.map(jnp.copy, params), tx), images, labels)
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state) if jnp.issubdtype(x.dtype, jnp.floating))
        out[dtype] = (float(m["loss"]), state["params"])
    assert abs(out["bfloat16"][0] - out[None][0]) / out[None][0] < 1e-2
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in
             zip(jax.tree.leaves(out["bfloat16"][1]), jax.tree.leaves(params))]
    assert max(moved) > 5e-5  # it trained
    diff = max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in
               zip(jax.tree.leaves(out["bfloat16"][1]), jax.tree.leaves(out[None][1])))
    assert diff < 2.5 * steps.LR[phase]  # Adam's first move is ~lr per element: bf16 may flip only tiny ones


def test_weight_decay_mask_follows_dino():
    cfg = vit.ViTConfig(depth=1)
    params = {"backbone": vit.param_shapes_as_arrays(cfg),
              "head": jax.tree.map(jnp.zeros, heads.param_shapes(heads.HeadConfig()),
                                   is_leaf=lambda x: isinstance(x, tuple))}
    mask = vit.flatten(steps.decay_mask(params))
    assert mask["backbone.blocks.0.attn.qkv.kernel"] and mask["backbone.pos_embed"] and mask["head.0.kernel"]
    assert not mask["backbone.blocks.0.norm1.scale"] and not mask["head.4.bias"] and not mask["backbone.norm.bias"]


TWO_DEVICES = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from train import steps
    from vitjax import heads, segmenter, vit
    assert len(jax.devices()) == 2
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("mlp", 7))
    k1, k2 = jax.random.split(jax.random.key(0))
    params = {"backbone": vit.init(k1, cfg.backbone), "head": heads.init(k2, cfg.head)}
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(4, 32, 32, 3), dtype=np.uint8)
    labels = rng.integers(-1, 7, size=(4, 4, 4)).astype(np.int32)
    out = {}
    for name, place in (("one", steps.Placement(None)), ("two", steps.Placement.create(batch_size=4))):
        for phase in steps.PHASES:
            tx = steps.optimizer(phase, params)
            state = place.state(steps.init_state(jax.tree.map(jnp.copy, params), tx))  # the step donates it
            step = steps.make_train_step(cfg, tx, phase)
            losses = []
            for _ in range(2):
                batch = place.batch(images, labels)
                state, m = step(state, *batch)
                losses.append(float(m["loss"]))
            total = float(sum(jnp.sum(x) for x in jax.tree.leaves(state["params"])))
            out[name, phase] = {"losses": losses, "sum": total, "batch_devices": len(batch[0].sharding.device_set)}
    json.dump({f"{k[0]}/{k[1]}": v for k, v in out.items()}, sys.stdout)
""")


def test_two_fake_devices_give_the_same_loss_as_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", TWO_DEVICES], env=env, capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[1], timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    for phase in steps.PHASES:
        one, two = out[f"one/{phase}"], out[f"two/{phase}"]
        assert one["batch_devices"] == 1 and two["batch_devices"] == 2  # really sharded over both devices
        np.testing.assert_allclose(two["losses"], one["losses"], rtol=1e-6)
        assert two["sum"] == pytest.approx(one["sum"], rel=1e-6)
        PARITY[f"train {phase}: 2 devices vs 1, loss rel"] = max(
            abs(a - b) / abs(b) for a, b in zip(two["losses"], one["losses"]))


def test_bench_steps_tiny_with_torch(capsys, tmp_path):
    from train import bench_steps

    argv = ["--resolution", "32", "--blocks", "1", "--steps", "1", "--rounds", "3", "--torch", "--bf16", "--json",
            str(tmp_path / "s.json")]
    assert bench_steps.main(argv) == 0
    out = capsys.readouterr().out
    assert "32x32: head step" in out and out.count("patches/s, ratio") == 2
    report = json.loads((tmp_path / "s.json").read_text())
    assert report["command"] == "python -m train.bench_steps " + " ".join(argv) and report["machine"]["cpus"] > 0
    (row,) = report["rows"]
    assert row["resolution"] == 32 and row["patches"] == 16 and report["rounds"] == 3
    for p in row["phases"].values():
        for key in ("vitjax", "vitjax_bf16", "torch"):
            assert len(p[f"{key}_round_s"]) == 3 and p[f"{key}_s"] == np.median(p[f"{key}_round_s"])
            assert p[f"{key}_patches_per_s"] == pytest.approx(16 / p[f"{key}_s"])
        per_round = np.array(p["torch_round_s"]) / np.array(p["vitjax_round_s"])  # paired by round
        assert (p["ratio"], p["ratio_min"], p["ratio_max"]) == pytest.approx(
            (np.median(per_round), per_round.min(), per_round.max()))
        per_round = np.array(p["vitjax_round_s"]) / np.array(p["vitjax_bf16_round_s"])
        assert p["bf16_over_f32"] == pytest.approx(np.median(per_round))
        assert p["bf16_ratio_min"] <= p["bf16_ratio"] <= p["bf16_ratio_max"]
    assert out.count("bf16 step") == 2
    assert bench_steps.main(["--resolution", "32", "--rounds", "0"]) == 2
    assert capsys.readouterr().err.strip() == "bench_steps: error: --rounds must be >= 1, got 0"
