"""The paper's CNN backbones (vitjax/resnet.py) against a PyTorch ResNet-50 written from torchvision's architecture
(convert/torch_resnet_reference.py), through the real converter CLI; parameter counts; BatchNorm in both modes;
the converter's refusals for ResNet files."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from convert import dino_to_flax, resnet_names
from vitjax import param_tree, resnet, store, vit

torch = pytest.importorskip("torch")
from convert.torch_resnet_reference import ResNet50Cut, resnet50_state_dict  # noqa: E402

# Backbone parameters of the cuts (convs + BatchNorm affines; running statistics are not parameters), by hand from
# torchvision's resnet50: stem 9,536 (conv1 9,408 + bn1 128), layer1 215,808, layer2 1,219,584; cnn32 adds
# layer3[0] 1,512,448, layer3[1] 1,117,184, ConvTranspose2d(1024, 512, 1) 524,800 and Conv2d(512, 512, 3) 2,359,808.
PARAMS = {"cnn24": 9_536 + 215_808 + 1_219_584, "cnn32": 9_536 + 215_808 + 1_219_584 + 1_512_448 + 1_117_184
          + 524_800 + 2_359_808}
HEAD = 512 * 200 + 200 + 200 * 100 + 100  # the MLP head up to its class layer


@pytest.fixture(scope="module")
def r50_pth(tmp_path_factory):
    path = tmp_path_factory.mktemp("r50") / "dino_resnet50_pretrain.pth"
    torch.save(resnet50_state_dict(0), path)
    return path


@pytest.fixture(scope="module")
def converted(r50_pth, tmp_path_factory):
    out = {}
    for arch in resnet.ARCHS:
        d = tmp_path_factory.mktemp(arch) / arch
        assert dino_to_flax.main(["--checkpoint", str(r50_pth), "--out", str(d), "--arch", arch]) == 0
        out[arch] = d
    return out


def test_parameter_counts_match_torchvision():
    for arch, n in PARAMS.items():
        shapes = param_tree.flatten(resnet.variable_shapes(resnet.ResNetConfig(arch))["params"])
        assert sum(int(np.prod(s)) for s in shapes.values()) == n
        ref = ResNet50Cut(arch)
        assert sum(p.numel() for p in ref.parameters()) == n
    # the paper's 1.6M / 7.1M include the head (512-200-100-C)
    assert round((PARAMS["cnn24"] + HEAD) / 1e6, 1) == 1.6 and round((PARAMS["cnn32"] + HEAD) / 1e6, 1) == 7.1


def test_names_are_torchvisions():
    sd = resnet50_state_dict(0)
    assert {k: tuple(v.shape) for k, v in sd.items() if not k.endswith("num_batches_tracked")} == \
        resnet_names.resnet50_shapes()
    for arch in resnet.ARCHS:
        ref = {k: tuple(v.shape) for k, v in ResNet50Cut(arch).state_dict().items()
               if not k.endswith("num_batches_tracked")}
        assert resnet_names.torch_shapes(resnet.ResNetConfig(arch)) == ref
    assert "params/layer1.0.downsample.0.kernel" in resnet_names.torch_names(resnet.ResNetConfig("cnn24"))


@pytest.mark.parametrize("arch", resnet.ARCHS)
@pytest.mark.parametrize("hw", [(240, 240), (480, 480), (240, 320)])
def test_features_match_pytorch_through_the_converter(arch, hw, converted, r50_pth):
    variables, config = resnet.load(converted[arch])
    assert config.arch == arch
    ref = ResNet50Cut(arch).eval()
    sd = torch.load(r50_pth, weights_only=True)
    if arch == "cnn32":  # the layers the converter initialised (not in a ResNet-50 file) go into the reference
        sd |= {k: torch.tensor(v) for k, v in resnet_names.to_torchvision(jax.device_get(variables)).items()
               if k.startswith(("upsample.", "refine."))}
    ref.load_state_dict({k: v for k, v in sd.items() if k in ref.state_dict()})
    x = torch.randn(1, 3, *hw, generator=torch.Generator().manual_seed(sum(hw)))
    with torch.no_grad():
        want = ref(x).numpy().transpose(0, 2, 3, 1)  # (1, H/8, W/8, 512)
    got = np.asarray(jax.jit(resnet.ResNetBackbone(config).apply)(variables, jnp.asarray(x.numpy().transpose(0, 2, 3, 1))))
    assert got.shape == want.shape == (1, hw[0] // 8, hw[1] // 8, 512)
    assert np.abs(want).max() > 1.0  # features that are not vanishing
    assert np.abs(got - want).max() <= 1e-4


def test_batchnorm_training_mode_is_torchs():
    """Batch statistics normalise; the running ones move by 0.1 towards the batch mean and unbiased variance."""
    x = np.random.default_rng(0).standard_normal((2, 5, 6, 8)).astype(np.float32) * 3 + 1
    bn = torch.nn.BatchNorm2d(8)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 1.5), bn.bias.uniform_(-0.5, 0.5)
        bn.running_mean.uniform_(-1, 1), bn.running_var.uniform_(0.5, 2)
    variables = {"params": {"scale": jnp.asarray(bn.weight.detach().numpy()), "bias": jnp.asarray(bn.bias.detach().numpy())},
                 "batch_stats": {"mean": jnp.asarray(bn.running_mean.numpy()), "var": jnp.asarray(bn.running_var.numpy())}}
    bn.train()
    with torch.no_grad():
        want = bn(torch.from_numpy(x.transpose(0, 3, 1, 2))).numpy().transpose(0, 2, 3, 1)
    got, updated = resnet.BatchNorm(train=True).apply(variables, jnp.asarray(x), mutable=["batch_stats"])
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(updated["batch_stats"]["mean"]), bn.running_mean.numpy(), atol=1e-6)
    np.testing.assert_allclose(np.asarray(updated["batch_stats"]["var"]), bn.running_var.numpy(), atol=1e-5)


@pytest.mark.parametrize("stride, hw", [(1, (6, 7)), (2, (7, 8)), (2, (6, 6))])
def test_pointwise_convolution_is_the_convolution(stride, hw):
    """A 1x1 convolution runs as one matmul over the strided pixels: bit-identical to conv_general_dilated in
    float32 (odd sizes included), and within bf16's rounding for bf16 inputs."""
    x = jax.random.normal(jax.random.key(0), (2, *hw, 24))
    kernel = jax.random.normal(jax.random.key(1), (1, 1, 24, 40))
    want = jax.lax.conv_general_dilated(x, kernel, (stride, stride), [(0, 0)] * 2,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))
    got = resnet.pointwise_conv(x, kernel, stride, vit.Execution())
    assert got.shape == want.shape == (2, -(-hw[0] // stride), -(-hw[1] // stride), 40)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    bf16 = resnet.pointwise_conv(x, kernel, stride, vit.Execution(compute_dtype="bfloat16"))
    assert bf16.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(bf16), np.asarray(want), atol=0.05 * float(jnp.abs(want).max()))


def _refused(capsys, args, out, fragment):
    assert dino_to_flax.main([str(a) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("dino_to_flax: error: ") and fragment in err, err
    assert not out.exists() and not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


def _without(sd, key):
    return {k: v for k, v in sd.items() if k != key}


RESNET_REFUSALS = {
    "missing-key": (lambda sd: _without(sd, "layer4.2.bn3.running_var"), "missing 1 keys: layer4.2.bn3.running_var"),
    "unexpected-key": (lambda sd: sd | {"layer1.0.extra": torch.zeros(3)}, "unexpected 1 keys: layer1.0.extra"),
    "mis-shaped": (lambda sd: sd | {"layer2.0.conv2.weight": torch.zeros(128, 128, 1, 1)},
                   "mis-shaped 1 keys: layer2.0.conv2.weight (128, 128, 1, 1) (expected (128, 128, 3, 3))"),
    "float-counter": (lambda sd: sd | {"bn1.num_batches_tracked": torch.zeros(3)},
                      "unexpected 1 keys: bn1.num_batches_tracked"),
}


@pytest.mark.parametrize("case", sorted(RESNET_REFUSALS))
def test_resnet_refusals(case, tmp_path, capsys):
    build, fragment = RESNET_REFUSALS[case]
    ckpt = tmp_path / "bad.pth"
    torch.save(build(resnet50_state_dict(0)), ckpt)
    _refused(capsys, ["--checkpoint", ckpt, "--out", tmp_path / "out", "--arch", "cnn24"], tmp_path / "out", fragment)


def test_the_wrong_family_or_no_cut_is_refused(r50_pth, dino_pth, tmp_path, capsys):
    out = tmp_path / "out"
    _refused(capsys, ["--checkpoint", dino_pth, "--out", out, "--arch", "cnn24"], out,
             f"--arch cnn24 needs a ResNet-50 checkpoint; {dino_pth.name} is a DINO ViT (blocks.<i>.*)")
    _refused(capsys, ["--checkpoint", r50_pth, "--out", out, "--arch", "vit"], out,
             f"--arch vit needs a ViT checkpoint; {r50_pth.name} is a ResNet-50 (layer1.0.*)")
    _refused(capsys, ["--checkpoint", r50_pth, "--out", out], out,
             f"{r50_pth.name} is a ResNet-50: choose the cut with --arch cnn24 or --arch cnn32")
    _refused(capsys, ["--checkpoint", r50_pth, "--out", out, "--arch", "cnn24", "--blocks", "2"], out,
             "--blocks cuts a ViT")


def test_backbone_directories_know_their_family(converted):
    meta = json.loads((converted["cnn32"] / "meta.json").read_text())
    assert meta["family"] == "resnet" and meta["config"] == {"arch": "cnn32"}
    assert meta["source"]["initialised"] == ["refine", "upsample"] and meta["param_count"] == PARAMS["cnn32"]
    with pytest.raises(store.CheckpointFormatError, match="holds a resnet backbone \\(cnn24\\), not a ViT"):
        vit.load(converted["cnn24"])


def test_random_dino_writes_a_resnet50_stand_in(tmp_path):
    from convert import random_dino

    out = tmp_path / "r50.pth"
    assert random_dino.main(["--arch", "resnet50", "--out", str(out)]) == 0
    sd = torch.load(out, weights_only=True)
    assert {k: tuple(v.shape) for k, v in sd.items() if not k.endswith("num_batches_tracked")} == \
        resnet_names.resnet50_shapes()
    assert sd["bn1.num_batches_tracked"].dtype == torch.int64
    assert random_dino.main(["--arch", "resnet50", "--out", str(out), "--overwrite"]) == 0  # its own stand-in


@pytest.mark.parametrize("h, w", [(120, 120), (7, 9), (8, 5), (1, 1)])
def test_max_pool_is_reduce_window_exactly(h, w):
    """The stem's MaxPool2d(3, 2, padding 1) as the maximum of 9 strided views: torch's -inf padding and output
    size, for even and odd sides."""
    x = jax.random.normal(jax.random.key(h * w), (2, h, w, 3))
    want = jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), [(0, 0), (1, 1), (1, 1), (0, 0)])
    got = resnet._max_pool_3x3_s2(x)
    assert got.shape == want.shape == (2, (h - 1) // 2 + 1, (w - 1) // 2 + 1, 3)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
