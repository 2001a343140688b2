"""The paper's CNN backbones: the first layers of DINO's ResNet-50 (torchvision's architecture), in Flax linen,
with torchvision's module names so that conversion is a rename and a transpose (`convert/resnet_names.py`).

    model = resnet.ResNetBackbone(resnet.ResNetConfig("cnn24"))
    variables = model.init(key, images)            # {"params": ..., "batch_stats": ...}
    features = model.apply(variables, images)      # (B, H/8, W/8, 512), eval mode (running statistics)

Cuts (the paper's CNN baselines of Table I, as the authors' code builds them):
- cnn24: conv1, bn1, relu, maxpool, layer1 (3 bottlenecks), layer2 (4): stride 8, 512 channels, the last
  ReLU removed.
- cnn32: the same, then layer3[0], layer3[1] (stride 16, 1024 channels, the last ReLU removed), then
  ConvTranspose2d(1024, 512, kernel 1, stride 2, output_padding 1) (`upsample`), ReLU, Conv2d(512, 512, 3,
  padding 1) (`refine`): 512 channels at stride 8 again.

Names (torch `weight` OIHW -> `kernel` HWIO; BatchNorm `weight`/`bias` -> params `scale`/`bias`, `running_mean`/
`running_var` -> batch_stats `mean`/`var`):

    conv1.kernel (7, 7, 3, 64)  bn1.{scale, bias}, batch_stats bn1.{mean, var}
    layer<L>.<i>.{conv1, conv2, conv3}.kernel, layer<L>.<i>.{bn1, bn2, bn3}, layer<L>.0.downsample.{0, 1}
    (torchvision's num_batches_tracked counters are dropped: with momentum 0.1 torch never reads them)
    upsample.{kernel (1, 1, 1024, 512), bias}, refine.{kernel (3, 3, 512, 512), bias}    (cnn32 only)

BatchNorm is torch's arithmetic: eval normalises with the running statistics, (x - mean) / sqrt(var + 1e-5);
training normalises with the batch's mean and biased variance and moves the running statistics by 0.1 towards
the batch's mean and unbiased variance (torch's momentum 0.1). Convolutions run in NHWC with the Execution's
precision and compute dtype (bf16 inputs, f32 accumulation, as `vitjax.matmul`).
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from vitjax import matmul, param_tree, store
from vitjax.execution import DEFAULT, Execution

ARCHS = ("cnn24", "cnn32")
STEM_CHANNELS = 64
EXPANSION = 4  # a bottleneck's output channels / its width
BN_EPS = 1e-5
BN_MOMENTUM = 0.1  # torch's: running = (1 - 0.1) * running + 0.1 * batch
# torchvision's resnet50: (layer, bottleneck width, stride of its first block, blocks). DINO's file has all four.
RESNET50_LAYERS = (("layer1", 64, 1, 3), ("layer2", 128, 2, 4), ("layer3", 256, 2, 6), ("layer4", 512, 2, 3))
CUT_BLOCKS = {"cnn24": {"layer1": 3, "layer2": 4}, "cnn32": {"layer1": 3, "layer2": 4, "layer3": 2}}
FEATURE_DIM = 512  # both cuts end in 512 channels at stride 8 (resolution.PATCH)


@dataclasses.dataclass(frozen=True)
class ResNetConfig:
    """Which cut of the ResNet-50. Frozen and hashable: a static argument to `jax.jit`."""

    arch: str = "cnn24"

    def __post_init__(self):
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {self.arch!r}")

    @property
    def layers(self) -> tuple:
        """(layer, width, stride, blocks kept) of the cut, in order."""
        keep = CUT_BLOCKS[self.arch]
        return tuple((name, w, s, keep[name]) for name, w, s, _ in RESNET50_LAYERS if name in keep)

    @property
    def dim(self) -> int:
        return FEATURE_DIM


def _torch_conv_init(key, shape, dtype=jnp.float32):
    """torch's default Conv2d init, kaiming_uniform(a=sqrt(5)): U(-1/sqrt(fan_in), 1/sqrt(fan_in)), HWIO."""
    bound = (shape[0] * shape[1] * shape[2]) ** -0.5
    return jax.random.uniform(key, shape, dtype, -bound, bound)


class Conv(nn.Module):
    """Conv2d with torch's padding (symmetric, `padding` pixels) on NHWC; kernel HWIO."""

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    use_bias: bool = False
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        k = self.kernel_size
        kernel = self.param("kernel", _torch_conv_init, (k, k, x.shape[-1], self.features))
        y = conv2d(x, kernel, self.stride, self.padding, self.execution)
        if self.use_bias:
            bound = (k * k * x.shape[-1]) ** -0.5
            y = y + self.param("bias", lambda key, s: jax.random.uniform(key, s, jnp.float32, -bound, bound),
                               (self.features,))
        return y


def conv2d(x, kernel, stride: int, padding: int, execution: Execution = DEFAULT):
    """What every `Conv` computes: x (B, H, W, Cin) NHWC, kernel (k, k, Cin, Cout) HWIO, torch's symmetric
    padding -> (B, H', W', Cout) float32, in the execution's precision and compute dtype."""
    if kernel.shape[0] == kernel.shape[1] == 1 and padding == 0:
        return pointwise_conv(x, kernel, stride, execution)
    ex = execution
    lhs, rhs = (x, kernel) if ex.compute_dtype is None else (x.astype(ex.compute_dtype), kernel.astype(ex.compute_dtype))
    return jax.lax.conv_general_dilated(lhs, rhs, (stride, stride), [(padding, padding)] * 2,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=ex.precision,
                                        preferred_element_type=jnp.float32)


def pointwise_conv(x, kernel, stride: int, execution: Execution = DEFAULT):
    """A 1x1 convolution as one matmul over the (strided) pixels: the same products and sums as
    conv_general_dilated (bit-identical in float32, tests/test_resnet.py), but XLA:CPU runs a convolution through
    its generic spatial-convolution kernel and a dot through its matmul, which is faster for the cuts' 1x1s
    (`python -m nav.bench.profile_cnn` times both). x (B, H, W, Cin), kernel (1, 1, Cin, Cout) ->
    (B, ceil(H / stride), ceil(W / stride), Cout) float32."""
    if stride != 1:
        x = x[:, ::stride, ::stride, :]
    y = matmul.einsum("bhwi,io->bhwo", x, kernel[0, 0], precision=execution.precision,
                      dtype=execution.compute_dtype)
    return y.astype(jnp.float32)


class BatchNorm(nn.Module):
    """torch.nn.BatchNorm2d over the channel (last) axis; see the module docstring for both modes."""

    train: bool = False

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if self.train:
            axes = tuple(range(x.ndim - 1))
            m = jnp.mean(x, axis=axes)
            v = jnp.mean(jnp.square(x - m), axis=axes)  # biased: what the batch is normalised with
            n = x.size // c
            if not self.is_initializing():
                mean.value = (1 - BN_MOMENTUM) * mean.value + BN_MOMENTUM * m
                var.value = (1 - BN_MOMENTUM) * var.value + BN_MOMENTUM * v * (n / max(n - 1, 1))
        else:
            m, v = mean.value, var.value
        return (x - m) * jax.lax.rsqrt(v + BN_EPS) * scale + bias


class Bottleneck(nn.Module):
    """torchvision's Bottleneck (ResNet v1.5: the stride on the 3x3 conv): 1x1, 3x3, 1x1 (x4 channels), with a
    1x1 strided projection (`downsample.0`, `downsample.1`) when the shape changes."""

    width: int
    stride: int = 1
    final_relu: bool = True
    train: bool = False
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        ex, out_ch = self.execution, self.width * EXPANSION
        y = nn.relu(BatchNorm(self.train, name="bn1")(Conv(self.width, 1, execution=ex, name="conv1")(x)))
        y = Conv(self.width, 3, self.stride, 1, execution=ex, name="conv2")(y)
        y = nn.relu(BatchNorm(self.train, name="bn2")(y))
        y = BatchNorm(self.train, name="bn3")(Conv(out_ch, 1, execution=ex, name="conv3")(y))
        if self.stride != 1 or x.shape[-1] != out_ch:
            x = Downsample(out_ch, self.stride, self.train, ex, name="downsample")(x)
        y = y + x
        return nn.relu(y) if self.final_relu else y


class Downsample(nn.Module):
    """torchvision's `downsample` Sequential: "0" a strided 1x1 conv, "1" its BatchNorm."""

    features: int
    stride: int
    train: bool = False
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        x = Conv(self.features, 1, self.stride, execution=self.execution, name="0")(x)
        return BatchNorm(self.train, name="1")(x)


class ResLayer(nn.Module):
    """The first `blocks` bottlenecks of one torchvision layer, named "0", "1", ... like `layer<L>.<i>`."""

    width: int
    stride: int
    blocks: int
    final_relu: bool = True
    train: bool = False
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        for i in range(self.blocks):
            relu = self.final_relu or i < self.blocks - 1
            x = Bottleneck(self.width, self.stride if i == 0 else 1, relu, self.train, self.execution, name=str(i))(x)
        return x


class TransposedUpsample(nn.Module):
    """ConvTranspose2d(Cin, Cout, kernel 1, stride 2, output_padding 1): `kernel` (1, 1, Cin, Cout) (torch's
    weight (Cin, Cout, 1, 1) transposed), `bias` (Cout,)."""

    features: int
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        # torch's init: kaiming_uniform(a=sqrt(5)) with fan_in = weight.size(1) * k * k = Cout, for both
        bound = self.features ** -0.5
        uniform = lambda key, s, dtype=jnp.float32: jax.random.uniform(key, s, dtype, -bound, bound)
        kernel = self.param("kernel", uniform, (1, 1, x.shape[-1], self.features))
        bias = self.param("bias", uniform, (self.features,))
        return _upsample_transposed_1x1_s2(x, kernel, bias, self.execution)


def _max_pool_3x3_s2(x):
    """MaxPool2d(3, stride 2, padding 1): torch pads with -inf. The maximum of the window's 9 strided views
    (exactly reduce_window's result, which XLA:CPU runs as a loop over each window: slower than one fusion of the views).
    x (B, H, W, C) -> (B, (H - 1) // 2 + 1, (W - 1) // 2 + 1, C)."""
    b, h, w, c = x.shape
    oh, ow = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    views = [jax.lax.slice(padded, (0, i, j, 0), (b, i + 2 * oh - 1, j + 2 * ow - 1, c), (1, 2, 2, 1))
             for i in range(3) for j in range(3)]
    return functools.reduce(jnp.maximum, views)


def _upsample_transposed_1x1_s2(x, kernel, bias, execution: Execution):
    """ConvTranspose2d(kernel 1, stride 2, output_padding 1): each input pixel (i, j) lands at (2i, 2j) of a
    (2H, 2W) map; every other position holds only the bias. x (B, H, W, Cin), kernel (1, 1, Cin, Cout)."""
    b, h, w, _ = x.shape
    y = matmul.einsum("bhwi,io->bhwo", x, kernel[0, 0], precision=execution.precision,
                      dtype=execution.compute_dtype)  # (B, H, W, Cout)
    out = jnp.zeros((b, h, 2, w, 2, y.shape[-1]), y.dtype).at[:, :, 0, :, 0].set(y)
    return out.reshape(b, 2 * h, 2 * w, y.shape[-1]) + bias


class ResNetBackbone(nn.Module):
    """(B, H, W, 3) normalised NHWC images -> (B, H/8, W/8, 512) features (H, W multiples of 8; cnn32: of 16)."""

    config: ResNetConfig = ResNetConfig()
    execution: Execution = DEFAULT
    train: bool = False

    @nn.compact
    def __call__(self, images):
        c, ex, train = self.config, self.execution, self.train
        x = Conv(STEM_CHANNELS, 7, 2, 3, execution=ex, name="conv1")(images)
        x = _max_pool_3x3_s2(nn.relu(BatchNorm(train, name="bn1")(x)))
        for li, (layer, width, stride, blocks) in enumerate(c.layers):
            last = li == len(c.layers) - 1  # the cut's last ReLU is removed
            x = ResLayer(width, stride, blocks, not last, train, ex, name=layer)(x)
        if c.arch == "cnn32":
            x = nn.relu(TransposedUpsample(FEATURE_DIM, ex, name="upsample")(x))
            x = Conv(FEATURE_DIM, 3, 1, 1, use_bias=True, execution=ex, name="refine")(x)
        return x  # (B, H/8, W/8, 512)


def _example_images():
    """The smallest input both cuts take (stride 16 inside cnn32): variable shapes do not depend on its size."""
    return jnp.zeros((1, 16, 16, 3), jnp.float32)


@functools.partial(jax.jit, static_argnums=1)
def init(key: jax.Array, config: ResNetConfig) -> dict:
    """Random variables {"params", "batch_stats"} with torch's default initialisation (convs and the
    transposed conv U(-1/sqrt(fan_in), 1/sqrt(fan_in)); BatchNorm scale 1, bias 0, mean 0, var 1)."""
    return ResNetBackbone(config).init(key, _example_images())


@functools.lru_cache(maxsize=8)
def _flat_shapes(config: ResNetConfig) -> tuple:
    abstract = jax.eval_shape(lambda k: ResNetBackbone(config).init(k, _example_images()), jax.random.key(0))
    return tuple((coll, tuple(param_tree.shapes(tree).items())) for coll, tree in abstract.items())


def calibrated_statistics(variables: dict, config: ResNetConfig, images) -> dict:
    """`variables` with BatchNorm running statistics measured on `images` (B, H, W, 3) normalised: what each
    BatchNorm sees when every earlier one normalises with its own measured statistics, i.e. one train-mode pass
    (batch mean, unbiased batch variance). For a random backbone, whose (0, 1) statistics match nothing."""
    _, updated = ResNetBackbone(config, train=True).apply(variables, images, mutable=["batch_stats"])
    # the pass moved each statistic by BN_MOMENTUM towards the batch's: recover the batch's own value
    measured = jax.tree.map(lambda new, old: (new - (1 - BN_MOMENTUM) * old) / BN_MOMENTUM,
                            updated["batch_stats"], variables["batch_stats"])
    return {**variables, "batch_stats": measured}


def variable_shapes(config: ResNetConfig) -> dict:
    """{"params": nested shapes, "batch_stats": nested shapes} of the cut, read off the module."""
    return {coll: param_tree.unflatten(dict(items)) for coll, items in _flat_shapes(config)}


def param_count(variables) -> int:
    """Trainable parameters (the "params" collection; running statistics are not parameters)."""
    return param_tree.param_count(variables["params"])


def save(out_dir, variables: dict, config: ResNetConfig, source: dict, *, overwrite: bool = False):
    """A backbone directory (vitjax/store.py, DIR/meta.json, "family": "resnet") holding {"params",
    "batch_stats"}, checked against `config`, then written atomically."""
    store.check_shapes(variables, param_tree.flatten(variable_shapes(config)), f"variables do not match {config.arch}")
    record = {"family": "resnet", "config": dataclasses.asdict(config), "param_count": param_count(variables),
              "source": source}
    return store.save(out_dir, variables, store.BACKBONE, record, overwrite=overwrite)


def load(path) -> tuple[dict, ResNetConfig]:
    """(variables {"params", "batch_stats"}, config) from a directory written by `convert.dino_to_flax --arch
    cnn24|cnn32`. No torch."""
    record = store.read_record(path, store.BACKBONE)
    if record.get("family") != "resnet":
        raise store.CheckpointFormatError(f"{path} holds a ViT backbone, not a ResNet cut")
    cfg = record.get("config")
    if not isinstance(cfg, dict) or set(cfg) != {"arch"}:
        raise store.CheckpointFormatError(f"{path}/meta.json config must be {{'arch': ...}}, got {cfg!r}")
    try:
        config = ResNetConfig(**cfg)
    except ValueError as e:
        raise store.CheckpointFormatError(f"{path}/meta.json config is invalid: {e}") from None
    return store.load_params(path, store.BACKBONE, param_tree.flatten(variable_shapes(config))), config
