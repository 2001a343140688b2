"""DINO ViT-S/8 as a Flax linen module, with DINO's parameter names, and the functional API around it.

    model = vit.VisionTransformer(vit.ViTConfig(depth=3))         # architecture only
    params = model.init(key, images)["params"]                     # or vit.init(key, config)
    tokens = model.apply({"params": params}, images)               # (B, 1 + H/8 * W/8, 384)

Parameter names mirror the DINO PyTorch state_dict, so conversion is a rename and a transpose
(`convert/dino_names.py`):

    cls_token (1, 1, 384)            pos_embed (1, 785, 384)
    patch_embed.proj.kernel (8, 8, 3, 384)  (torch: weight (384, 3, 8, 8))
    blocks.<i>.norm1.{scale, bias}   blocks.<i>.attn.qkv.{kernel (384, 1152), bias}
    blocks.<i>.attn.proj.{kernel (384, 384), bias}   blocks.<i>.norm2.{scale, bias}
    blocks.<i>.mlp.fc1.{kernel (384, 1536), bias}    blocks.<i>.mlp.fc2.{kernel (1536, 384), bias}
    norm.{scale, bias}

A truncated backbone keeps `blocks[:depth]` and still applies the final `norm`. How the module runs (matmul
precision, attention blocking, bf16) is its second field, an `Execution`, never part of the architecture.
Intermediates come back the Flax way, in the "intermediates" collection (`mutable=["intermediates"]`): every
block sows its output tokens (`blocks/<i>/tokens`), and with `keep_attention="full"` / `"cls"` the last block
sows its softmax attention (`blocks/<depth-1>/attn/attention`): all rows (B, heads, 1 + N, 1 + N), or only
the CLS query's row (B, heads, 1 + N) with every block on the memory-efficient path.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp

from vitjax import attention as attention_lib
from vitjax import execution as execution_lib
from vitjax import matmul, param_tree, resolution, store
from vitjax import drop_path as drop_path_lib
from vitjax import pos_embed as pos_embed_lib
from vitjax.execution import DEFAULT, Execution
from vitjax.layers import Dense, LayerNorm, gelu, torch_uniform, trunc_normal_002

# The dotted-name helpers, here too because every user of vit params needs them.
flatten, unflatten, param_count = param_tree.flatten, param_tree.unflatten, param_tree.param_count
KEEP_ATTENTION = (None, "full", "cls")


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """Architecture of a (possibly truncated) ViT-S/8. Frozen and hashable: a static argument to `jax.jit`."""

    depth: int = 12
    patch_size: int = resolution.PATCH
    dim: int = 384
    num_heads: int = 6
    mlp_dim: int = 1536
    pos_grid: int = 28  # the pretraining grid: 224 / 8
    ln_eps: float = 1e-6

    def __post_init__(self):
        if not 1 <= self.depth <= 12:
            raise ValueError(f"depth must be 1..12 for ViT-S/8, got {self.depth}")
        if self.dim % self.num_heads:
            raise ValueError(f"dim {self.dim} is not divisible by num_heads {self.num_heads}")

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads

    @classmethod
    def from_record(cls, fields: dict) -> "ViTConfig":
        """From a saved record; execution fields that checkpoints written before the split still hold are
        dropped (they never described the network). Unknown fields raise TypeError."""
        return cls(**{k: v for k, v in fields.items() if k not in execution_lib.FIELDS})


def check_image_shape(shape, config: ViTConfig):
    if len(shape) != 4 or shape[-1] != 3:
        raise ValueError(f"images must be (B, H, W, 3) NHWC, got shape {tuple(shape)}")
    h, w = shape[1], shape[2]
    s = config.patch_size
    if h % s or w % s or h == 0 or w == 0:
        raise ValueError(f"image height and width must be positive multiples of {s}, got {h}x{w}")


class PatchProjection(nn.Module):
    """Conv2d(3, 384, kernel 8, stride 8) as a reshape and one matmul: (B, H, W, 3) -> (B, H/8, W/8, 384).
    Kernel HWIO (8, 8, 3, 384); torch's default Conv2d init, which DINO keeps."""

    config: ViTConfig
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, images):
        c, s = self.config, self.config.patch_size
        fan_in = 3 * s * s
        kernel = self.param("kernel", torch_uniform(fan_in), (s, s, 3, c.dim))
        bias = self.param("bias", torch_uniform(fan_in), (c.dim,))
        b, h, w, ch = images.shape
        x = images.reshape(b, h // s, s, w // s, s, ch).transpose(0, 1, 3, 2, 4, 5)  # (B, gh, gw, 8, 8, 3)
        x = x.reshape(b, h // s, w // s, s * s * ch)  # (B, gh, gw, 192), (ky, kx, c) order = kernel's HWI order
        ex = self.execution
        return matmul.einsum("bhwk,kd->bhwd", x, kernel.reshape(s * s * ch, c.dim), precision=ex.precision,
                             dtype=ex.compute_dtype) + bias


class PatchEmbed(nn.Module):
    config: ViTConfig
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, images):
        return PatchProjection(self.config, self.execution, name="proj")(images)


class Attention(nn.Module):
    """Multi-head self-attention (qkv, proj); the score matrix is formed in vitjax/attention.py."""

    config: ViTConfig
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x, keep_attention: str | None = None):
        c, ex = self.config, self.execution
        b, n, d = x.shape
        qkv = Dense(3 * d, ex, name="qkv")(x)  # (B, N, 1152), laid out as (3, heads, head_dim)
        qkv = qkv.reshape(b, n, 3, c.num_heads, c.head_dim)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # each (B, N, heads, head_dim)
        out, probs = attention_lib.multi_head_attention(
            q, k, v, return_probs=keep_attention == "full", chunk=ex.attention_chunk, precision=ex.precision,
            dtype=ex.compute_dtype, impl=ex.attention,
        )
        if keep_attention == "cls":  # only the CLS query's row, recomputed: (B, heads, 1 + N), no (N, N) matrix
            _, cls_probs = attention_lib.dense_attention(q[:, :1], k, v, return_probs=True, precision=ex.precision,
                                                         dtype=ex.compute_dtype)
            probs = cls_probs[:, :, 0]
        if probs is not None:
            self.sow("intermediates", "attention", probs)
        return Dense(d, ex, name="proj")(out.reshape(b, n, d))


class Mlp(nn.Module):
    config: ViTConfig
    execution: Execution = DEFAULT

    @nn.compact
    def __call__(self, x):
        y = Dense(self.config.mlp_dim, self.execution, name="fc1")(x)
        y = gelu(y)  # (B, N, 1536), exact (erf) GELU, like nn.GELU
        return Dense(self.config.dim, self.execution, name="fc2")(y)


class Block(nn.Module):
    """Pre-norm block: x + attn(norm1(x)), then x + mlp(norm2(x)). x: (B, N, 384). `drop_path` > 0 (training
    only, the DINO student): each residual branch is stochastic depth (vitjax/drop_path.py), masks drawn apart."""

    config: ViTConfig
    execution: Execution = DEFAULT
    drop_path: float = 0.0

    @nn.compact
    def __call__(self, x, keep_attention: str | None = None):
        c, ex = self.config, self.execution

        def branch(y):  # no rng is asked for when the rate is 0 (inference, the teacher)
            if not self.drop_path:
                return y
            return drop_path_lib.drop_path(y, self.drop_path, self.make_rng(drop_path_lib.RNG))

        x = x + branch(Attention(c, ex, name="attn")(LayerNorm(c.ln_eps, name="norm1")(x), keep_attention))
        x = x + branch(Mlp(c, ex, name="mlp")(LayerNorm(c.ln_eps, name="norm2")(x)))
        self.sow("intermediates", "tokens", x)
        return x


class Blocks(nn.Module):
    """The first `depth` blocks, named "0", "1", ... like the state_dict's `blocks.<i>`; DINO's stochastic depth
    decay rule gives block i the rate linspace(0, drop_path_rate, depth)[i]."""

    config: ViTConfig
    execution: Execution = DEFAULT
    drop_path_rate: float = 0.0

    @nn.compact
    def __call__(self, x, keep_attention: str | None = None):
        last = self.config.depth - 1
        rates = drop_path_lib.block_rates(self.drop_path_rate, self.config.depth)
        for i in range(self.config.depth):
            x = Block(self.config, self.execution, rates[i], name=str(i))(x, keep_attention if i == last else None)
        return x


class VisionTransformer(nn.Module):
    """Tokens after the final norm, (B, 1 + H/8 * W/8, 384); CLS first, then patches in row-major order.

    `images`: float32 (B, H, W, 3), already normalised with the ImageNet mean/std; H, W multiples of 8.
    `pos_embed`: the embedding already resized to this grid (`pos_embed_for`), instead of interpolating the
    `pos_embed` parameter on every call. `keep_attention`: see the module docstring. `patch_mask` (B, N) bool
    with `mask_embed` (1, 384): masked image modelling (the iBOT student of train.pretrain --patch-loss-weight):
    every masked patch's embedding is replaced by `mask_embed` before the CLS token and position embedding.
    """

    config: ViTConfig
    execution: Execution = DEFAULT
    drop_path_rate: float = 0.0  # stochastic depth in training (the DINO student: 0.1); not architecture

    @nn.compact
    def __call__(self, images, *, pos_embed=None, keep_attention: str | None = None, patch_mask=None,
                 mask_embed=None):
        c = self.config
        if keep_attention not in KEEP_ATTENTION:
            raise ValueError(f"keep_attention must be one of {KEEP_ATTENTION}, got {keep_attention!r}")
        check_image_shape(images.shape, c)
        cls_token = self.param("cls_token", trunc_normal_002, (1, 1, c.dim))
        pos_param = self.param("pos_embed", trunc_normal_002, (1, 1 + c.pos_grid**2, c.dim))
        b, h, w, _ = images.shape
        gh, gw = h // c.patch_size, w // c.patch_size
        x = PatchEmbed(c, self.execution, name="patch_embed")(images).reshape(b, gh * gw, c.dim)
        if patch_mask is not None:
            x = jnp.where(patch_mask[..., None], mask_embed.astype(x.dtype), x)  # (B, N, 384)
        x = jnp.concatenate([jnp.broadcast_to(cls_token, (b, 1, c.dim)), x], axis=1)  # (B, 1 + N, 384)
        if pos_embed is None:
            pos_embed = pos_embed_lib.resize_pos_embed(pos_param, (gh, gw), c.pos_grid)
        if pos_embed.shape != (1, 1 + gh * gw, c.dim):
            raise ValueError(f"pos_embed has shape {tuple(pos_embed.shape)}, a {gh}x{gw} grid needs "
                             f"{(1, 1 + gh * gw, c.dim)}")
        x = Blocks(c, self.execution, self.drop_path_rate, name="blocks")(x + pos_embed, keep_attention)
        return LayerNorm(c.ln_eps, name="norm")(x)


def _example_images(config: ViTConfig):
    """The smallest input (one patch): what `init` traces; parameter shapes do not depend on the input size."""
    return jnp.zeros((1, config.patch_size, config.patch_size, 3), jnp.float32)


@functools.partial(jax.jit, static_argnums=1)
def init(key: jax.Array, config: ViTConfig) -> dict:
    """A random backbone with DINO's initialisation (`VisionTransformer.init`'s params).

    DINO applies trunc_normal_(std=0.02, a=-2, b=2) to cls_token, pos_embed and every Linear weight (the bounds
    are absolute, i.e. +-100 std: effectively a plain normal), zero Linear biases, LayerNorm weight 1 / bias 0.
    The patch-embedding Conv2d keeps PyTorch's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias.
    """
    return VisionTransformer(config).init(key, _example_images(config))["params"]


def param_shapes_as_arrays(config: ViTConfig) -> dict:
    """The module's parameters as jax.ShapeDtypeStruct leaves: an abstract param tree (no memory)."""
    return jax.eval_shape(lambda k: VisionTransformer(config).init(k, _example_images(config))["params"],
                          jax.random.key(0))


@functools.lru_cache(maxsize=32)
def _flat_shapes(config: ViTConfig) -> tuple:
    return tuple(param_tree.shapes(param_shapes_as_arrays(config)).items())


def param_shapes(config: ViTConfig) -> dict:
    """The nested dict of parameter shapes for `config`, read off the module (the one source of names)."""
    return param_tree.unflatten(dict(_flat_shapes(config)))


def pos_embed_for(params, grid: tuple[int, int], config: ViTConfig):
    """The position embedding interpolated to a (gh, gw) patch grid, (1, 1 + gh*gw, 384): what `apply` computes
    on every call unless it is given this (a robot loop at a fixed resolution computes it once)."""
    return pos_embed_lib.resize_pos_embed(params["pos_embed"], grid, config.pos_grid)


def cast_kernels(params, dtype):
    """params with every matmul kernel stored in `dtype` (biases, norms, embeddings stay float32): with
    compute_dtype="bfloat16" the per-call kernel casts then vanish."""
    return {k: cast_kernels(v, dtype) if isinstance(v, dict) else (v.astype(dtype) if k == "kernel" else v)
            for k, v in params.items()}


def apply(params, images, config: ViTConfig, *, execution: Execution | None = None, pos_embed=None,
          return_attention: bool | str = False):
    """Tokens after the final norm, (B, 1 + H/8 * W/8, 384): `VisionTransformer(config, execution).apply`.

    `return_attention` is deprecated: use `apply_with_attention` (True -> rows="full", "cls" -> rows="cls").
    """
    if return_attention:
        warnings.warn("vit.apply(return_attention=...) is deprecated; use vit.apply_with_attention",
                      DeprecationWarning, stacklevel=2)
        rows = "cls" if return_attention == "cls" else "full"
        return apply_with_attention(params, images, config, rows=rows, execution=execution, pos_embed=pos_embed)
    model = VisionTransformer(config, execution_lib.resolve(execution))
    return model.apply({"params": params}, images, pos_embed=pos_embed)


def apply_with_attention(params, images, config: ViTConfig, *, rows: str = "full", execution: Execution | None = None,
                         pos_embed=None):
    """(tokens, attn): the last block's softmax attention, read from the sown intermediates.

    rows="full": attn (B, heads, 1 + N, 1 + N) (the last block takes the dense path); rows="cls": only the CLS
    query's row (B, heads, 1 + N), every block memory-efficient (what attention maps need; 960x960 fits)."""
    if rows not in ("full", "cls"):
        raise ValueError(f"rows must be 'full' or 'cls', got {rows!r}")
    model = VisionTransformer(config, execution_lib.resolve(execution))
    tokens, state = model.apply({"params": params}, images, pos_embed=pos_embed, keep_attention=rows,
                                mutable=["intermediates"])
    (attn,) = state["intermediates"]["blocks"][str(config.depth - 1)]["attn"]["attention"]
    return tokens, attn


def patch_features(params, images, config: ViTConfig, *, execution: Execution | None = None, pos_embed=None):
    """Patch tokens on their grid, CLS dropped: (B, H/8, W/8, 384)."""
    tokens = apply(params, images, config, execution=execution, pos_embed=pos_embed)
    return tokens_to_grid(tokens, images.shape, config)


def tokens_to_grid(tokens, image_shape, config: ViTConfig):
    """(B, 1 + N, 384) tokens of (B, H, W, 3) images -> patch tokens (B, H/8, W/8, 384), CLS dropped."""
    b, h, w = image_shape[:3]
    return tokens[:, 1:].reshape(b, h // config.patch_size, w // config.patch_size, config.dim)


def save(out_dir, params: dict, config: ViTConfig, source: dict, *, overwrite: bool = False) -> Path:
    """A backbone directory (vitjax/store.py, DIR/meta.json): params checked against `config`, then written."""
    store.check_shapes(params, param_tree.flatten(param_shapes(config)),
                       f"params do not match ViT-S/8 depth {config.depth}")
    record = {"config": dataclasses.asdict(config), "depth": config.depth, "param_count": param_count(params),
              "source": source}
    return store.save(out_dir, params, store.BACKBONE, record, overwrite=overwrite)


def config_from_record(record: dict) -> ViTConfig:
    fields = {f.name for f in dataclasses.fields(ViTConfig)} | set(execution_lib.FIELDS)
    cfg = record.get("config")
    if not isinstance(cfg, dict) or cfg.keys() - fields:
        extra = sorted(cfg.keys() - fields) if isinstance(cfg, dict) else cfg
        raise store.CheckpointFormatError(f"meta.json config has unknown fields: {extra}")
    try:
        return ViTConfig.from_record(cfg)
    except (TypeError, ValueError) as e:
        raise store.CheckpointFormatError(f"meta.json config is invalid: {e}") from None


def load(path) -> tuple[dict, ViTConfig]:
    """(params, config) from a directory written by `python -m convert.dino_to_flax` (or `save`). No torch."""
    record = store.read_record(path, store.BACKBONE)
    if record.get("family", "vit") != "vit":
        raise store.CheckpointFormatError(
            f"{path} holds a {record.get('family')} backbone ({(record.get('config') or {}).get('arch')}), not a ViT")
    config = config_from_record(record)
    params = store.load_params(path, store.BACKBONE, param_tree.flatten(param_shapes(config)))
    return params, config
