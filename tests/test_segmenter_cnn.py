"""The segmenter with a ResNet-50 cut as its backbone: train steps against PyTorch (BatchNorm statistics frozen in
both phases), the saved model, the robot's per-frame step, and train.run end to end with --arch."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import steps
from train.datasets import synthetic_voc
from vitjax import backbones, heads, nav, param_tree, preprocess, resnet, segmenter

ROOT = Path(__file__).resolve().parents[1]
R = 32  # cnn24: a 4x4 class map
C = 5


def _batch(seed):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, size=(2, R, R, 3), dtype=np.uint8)
    labels = rng.integers(-1, C, size=(2, R // 8, R // 8)).astype(np.int32)
    return images, labels


@pytest.fixture(scope="module")
def reference():
    """A torch ResNet-50 cut with DINO-format random weights and non-trivial statistics, our params from it."""
    torch = pytest.importorskip("torch")
    from convert import resnet_names
    from convert.torch_resnet_reference import ResNet50Cut, resnet50_state_dict

    sd = resnet50_state_dict(seed=4)
    ref = ResNet50Cut("cnn24")
    ref.load_state_dict(sd, strict=False)
    ref.eval()  # BatchNorm with the running statistics: what both phases train with
    config = segmenter.SegmenterConfig(resnet.ResNetConfig("cnn24"), heads.HeadConfig("mlp", C, dim=512))
    flat = {k: v.numpy() for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    entries = backbones.entries(resnet_names.from_torchvision(flat, config.backbone), config.backbone)
    params = {**entries, "head": heads.init(jax.random.key(1), config.head)}
    return torch, ref, config, params


def _torch_loss(torch, ref, head, images, labels):
    x = torch.from_numpy(np.asarray(preprocess.normalize_uint8(images))).permute(0, 3, 1, 2).contiguous()
    lp = head(ref(x).permute(0, 2, 3, 1))  # (B, h, w, C)
    return torch.nn.functional.nll_loss(lp.permute(0, 3, 1, 2).contiguous(), torch.from_numpy(labels).long(),
                                        ignore_index=-1)


def _ours_as_torch(params) -> dict:
    from convert import resnet_names

    return resnet_names.to_torchvision({"params": params["backbone"], "batch_stats": params["batch_stats"]})


def test_finetune_step_matches_torch_adamw_with_frozen_statistics(reference):
    torch, ref, config, params = reference
    images, labels = _batch(0)
    from convert import torch_reference

    head_t = torch_reference.head_from_params(params["head"])
    named = list(ref.named_parameters()) + [(f"head.{n}", p) for n, p in head_t.named_parameters()]
    opt = torch.optim.AdamW([{"params": [p for _, p in named if p.ndim >= 2]},
                             {"params": [p for _, p in named if p.ndim < 2], "weight_decay": 0.0}],
                            lr=1e-4, weight_decay=0.01)
    loss_t = _torch_loss(torch, ref, head_t, images, labels)
    loss_t.backward()
    opt.step()

    before = jax.tree.map(np.array, params)
    tx = steps.optimizer("finetune", params)
    state, out = steps.make_train_step(config, tx, "finetune")(
        steps.init_state(jax.tree.map(jnp.copy, params), tx), jnp.asarray(images), jnp.asarray(labels))
    assert abs(float(out["loss"]) - loss_t.item()) / loss_t.item() < 1e-5
    ours = _ours_as_torch(state["params"])
    torch_sd = {k: v.detach().numpy() for k, v in ref.state_dict().items()}
    # Adam's first step is lr * sign(g) where |g| >> eps: compare where torch's gradient is not float noise.
    moved = {k: np.abs(ours[k] - torch_sd[k]) for k, p in ref.named_parameters()}
    grads = jax.grad(steps.loss_fn)(params, jnp.asarray(images), jnp.asarray(labels), config, False)
    grads = _ours_as_torch({**grads, "batch_stats": params["batch_stats"]})
    scale = max(float(np.abs(p.grad.numpy()).max()) for _, p in ref.named_parameters())
    assert max(float(np.abs(grads[k] - p.grad.numpy()).max()) for k, p in ref.named_parameters()) < 1e-5 * scale
    well = {k: np.abs(p.grad.numpy()) >= 1e-7 for k, p in ref.named_parameters()}
    assert sum(int(w.sum()) for w in well.values()) > 0.5 * sum(w.size for w in well.values())
    assert max(float(moved[k][well[k]].max(initial=0.0)) for k in moved) < 1e-6
    assert float(np.abs(ours["layer2.3.conv3.weight"] - _ours_as_torch(before)["layer2.3.conv3.weight"]).max()) > 5e-5
    # the running statistics: exactly what they were (and what torch's eval-mode forward left them)
    for a, b in zip(jax.tree.leaves(state["params"]["batch_stats"]), jax.tree.leaves(before["batch_stats"])):
        np.testing.assert_array_equal(np.asarray(a), b)
    for k in ("bn1.running_mean", "layer2.3.bn3.running_var"):
        np.testing.assert_array_equal(ours[k], torch_sd[k])


def test_head_step_changes_only_the_head(reference):
    _, _, config, params = reference
    before = jax.tree.map(np.array, params)
    tx = steps.optimizer("head", params)
    state, _ = steps.make_train_step(config, tx, "head")(
        steps.init_state(jax.tree.map(jnp.copy, params), tx), *map(jnp.asarray, _batch(1)))
    for part in ("backbone", "batch_stats"):
        for a, b in zip(jax.tree.leaves(state["params"][part]), jax.tree.leaves(before[part])):
            np.testing.assert_array_equal(np.asarray(a), b)
    assert float(np.abs(np.asarray(state["params"]["head"]["0"]["kernel"]) - before["head"]["0"]["kernel"]).max()) > 5e-4


@pytest.mark.parametrize("arch", resnet.ARCHS)
def test_saved_cnn_model_loads_and_steers(tmp_path, arch):
    config = segmenter.SegmenterConfig(resnet.ResNetConfig(arch), heads.HeadConfig("mlp", 7, dim=512))
    params = segmenter.init(jax.random.key(0), config)
    assert set(params) == {"backbone", "batch_stats", "head"}
    segmenter.save(tmp_path / "model", params, config, [f"c{i}" for i in range(7)], 64, {"init": "random"})
    record = json.loads((tmp_path / "model" / "model.json").read_text())
    assert record["resnet"] == {"arch": arch} and "vit" not in record
    model = segmenter.load(tmp_path)
    assert model.config == config
    loaded, written = param_tree.flatten(model.params), param_tree.flatten(params)
    assert loaded.keys() == written.keys()
    for k in written:
        np.testing.assert_array_equal(np.asarray(loaded[k]), np.asarray(written[k]))
    frame = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    phi, out = nav.step(nav.pilot(model, resolution=64), frame, nav.initial_state())
    assert out["class_map"].shape == (8, 8)
    # the per-frame function classifies what the model predicts on the resized frame
    from vitjax import image_resize

    expected = model.predict(image_resize.resize_linear(jnp.asarray(frame), (64, 64))[None])[0]
    np.testing.assert_array_equal(np.asarray(out["class_map"]), np.asarray(expected))
    bf16 = nav.pilot(model, resolution=64, compute_dtype="bfloat16")
    agree = float(np.mean(np.asarray(nav.step(bf16, frame, phi)[1]["class_map"]) == np.asarray(out["class_map"])))
    assert agree >= 0.9


def test_cnn32_needs_inputs_of_sixteen():
    model = segmenter.Segmenter(segmenter.init(jax.random.key(0), _cnn_config("cnn32")), _cnn_config("cnn32"),
                                tuple("abcdefg"), 64, {})
    with pytest.raises(ValueError, match="resolution must be a positive multiple of 16, got 72"):
        nav.pilot(model, resolution=72)


def _cnn_config(arch):
    return segmenter.SegmenterConfig(resnet.ResNetConfig(arch), heads.HeadConfig("mlp", 7, dim=512))


def test_a_head_that_does_not_fit_the_backbone_is_refused():
    with pytest.raises(ValueError, match="head input 384 != cnn24 features 512"):
        segmenter.SegmenterConfig(resnet.ResNetConfig("cnn24"), heads.HeadConfig("mlp", 7))


# --- train.run with a CNN backbone -------------------------------------------------------------------------------

TINY = ["--resolution", "32", "--epochs-head", "1", "--epochs-finetune", "1", "--epoch-size", "4",
        "--batch-size", "2", "--workers", "1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return synthetic_voc.write(tmp_path_factory.mktemp("voc") / "voc", size=48,
                               counts=(("train", 4), ("val", 2), ("test", 2)))


def _train(*args):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", "train.run", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


def test_train_run_random_cnn_then_continue_from_its_model(data, tmp_path):
    out = tmp_path / "cnn"
    proc = _train("--data", data, "--init", "random", "--arch", "cnn24", "--preset", "cpu", "--out", out, *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    saved = json.loads((out / "config.json").read_text())
    assert saved["arch"] == "cnn24" and saved["blocks"] is None  # the preset's --blocks 3 is for ViTs
    assert saved["model"]["resnet"] == {"arch": "cnn24"} and saved["model"]["head"]["dim"] == 512
    model = segmenter.load(out)
    assert model.config.backbone == resnet.ResNetConfig("cnn24") and model.resolution == 32
    # the random backbone's statistics were measured on the first training frames, then kept by the head phase
    # and by finetune (frozen in both phases)
    from train import run as train_run
    from train.datasets import voc as voc_dataset

    fresh = segmenter.init(jax.random.key(0), model.config)
    split = voc_dataset.load_split(data, "train", len(voc_dataset.read_class_names(data)))
    calibrated = train_run.calibrate_statistics(fresh, model.config, split, 32)
    for a, b in zip(jax.tree.leaves(model.params["batch_stats"]), jax.tree.leaves(calibrated["batch_stats"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    again = _train("--data", data, "--init", out, "--phase", "finetune", "--out", tmp_path / "again", *TINY)
    assert again.returncode == 0, again.stderr[-3000:]
    assert segmenter.load(tmp_path / "again").config == model.config


def test_train_run_from_a_converted_cnn_backbone(data, tmp_path):
    pytest.importorskip("torch")
    pth = tmp_path / "r50.pth"
    for module, args in (("convert.random_dino", ["--arch", "resnet50", "--out", pth]),
                         ("convert.dino_to_flax", ["--checkpoint", pth, "--out", tmp_path / "bb", "--arch", "cnn32"])):
        proc = subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=ROOT, capture_output=True,
                              text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
    proc = _train("--data", data, "--init", tmp_path / "bb", "--phase", "head", "--out", tmp_path / "run", *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    model = segmenter.load(tmp_path / "run")
    converted, _ = backbones.load(tmp_path / "bb")
    for part in ("backbone", "batch_stats"):  # the head phase leaves the converted backbone as it came
        for a, b in zip(jax.tree.leaves(model.params[part]), jax.tree.leaves(converted[part])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("args, message", [
    (["--init", "random", "--arch", "cnn24", "--blocks", "2"],
     "train.run: error: --blocks keeps ViT blocks; the cnn24 backbone is used whole (drop --blocks)"),
    (["--init", "random", "--arch", "resnet"], "argument --arch: invalid choice: 'resnet'"),
])
def test_train_run_refuses_bad_cnn_settings(data, tmp_path, args, message):
    proc = _train("--data", data, "--out", tmp_path / "x", *args, *TINY)
    assert proc.returncode == 2 and message in proc.stderr.strip().splitlines()[-1], proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "x").exists()


def test_arch_that_contradicts_the_backbone_dir_is_refused(data, tmp_path):
    from vitjax import vit

    vit.save(tmp_path / "bb", vit.init(jax.random.key(0), vit.ViTConfig(depth=1)), vit.ViTConfig(depth=1), {})
    proc = _train("--data", data, "--init", tmp_path / "bb", "--arch", "cnn24", "--out", tmp_path / "x", *TINY)
    assert proc.returncode == 2, proc.stderr
    assert f"--arch cnn24: --init {tmp_path / 'bb'} holds a vit-1 backbone" in proc.stderr


def test_calibrated_statistics_are_what_train_mode_batchnorm_measures():
    """One train-mode pass over the frames: the eval-mode forward with the measured statistics normalises every
    BatchNorm's input as the train-mode forward does (batch statistics, up to n/(n-1) in the variance)."""
    torch = pytest.importorskip("torch")
    from convert import resnet_names
    from convert.torch_resnet_reference import ResNet50Cut

    config = resnet.ResNetConfig("cnn24")
    variables = resnet.init(jax.random.key(0), config)
    images = jax.random.normal(jax.random.key(1), (3, 32, 48, 3))
    measured = resnet.calibrated_statistics(variables, config, images)
    # torch: momentum None = the cumulative average, which after one batch is that batch's statistics
    ref = ResNet50Cut("cnn24")
    ref.load_state_dict({k: torch.from_numpy(v) for k, v in resnet_names.to_torchvision(variables).items()}, strict=False)
    for m in ref.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None
    ref.train()
    with torch.no_grad():
        ref(torch.from_numpy(np.asarray(images)).permute(0, 3, 1, 2).contiguous())
    ours = resnet_names.to_torchvision(measured)
    for k, v in ref.state_dict().items():
        if k.endswith(("running_mean", "running_var")):
            np.testing.assert_allclose(ours[k], v.numpy(), rtol=2e-4, atol=2e-5)
    assert float(np.abs(ours["layer2.3.bn3.running_var"] - 1).max()) > 0.1  # not the (0, 1) it started from
