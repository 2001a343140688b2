"""DINO ViT-S/8 as pure functions of (params, images).

Params are a plain nested dict whose names mirror the DINO PyTorch state_dict, so that conversion is a rename
and a transpose (see `convert/dino_names.py`):

    cls_token (1, 1, 384)            pos_embed (1, 785, 384)
    patch_embed.proj.kernel (8, 8, 3, 384)  (torch: weight (384, 3, 8, 8))
    blocks.<i>.norm1.{scale, bias}   blocks.<i>.attn.qkv.{kernel (384, 1152), bias}
    blocks.<i>.attn.proj.{kernel (384, 384), bias}   blocks.<i>.norm2.{scale, bias}
    blocks.<i>.mlp.fc1.{kernel (384, 1536), bias}    blocks.<i>.mlp.fc2.{kernel (1536, 384), bias}
    norm.{scale, bias}

Dense kernels are (in, out) (torch Linear weights transposed); LayerNorm weights are called `scale`.
Blocks are keyed by their index as a string, like the state_dict. A truncated backbone keeps `blocks[:depth]`
and still applies the final `norm`.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from vitjax import attention as attention_lib
from vitjax import matmul
from vitjax import pos_embed as pos_embed_lib


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """Architecture of a (possibly truncated) ViT-S/8. Frozen and hashable: a static argument to `jax.jit`."""

    depth: int = 12
    patch_size: int = 8
    dim: int = 384
    num_heads: int = 6
    mlp_dim: int = 1536
    pos_grid: int = 28  # the pretraining grid: 224 / 8
    ln_eps: float = 1e-6
    # Matmul precision: None = the backend's default (full f32 on CPU; TF32/bf16 passes on GPU/TPU).
    # "highest" gives PyTorch-f32 parity on accelerators at some speed cost.
    precision: str | None = None
    # Most query rows per block of the memory-efficient attention (vitjax/attention.py; None: dense attention
    # with autodiff). A sequence of up to this many tokens is one block; longer ones are split into equal
    # blocks. 256 is the best or within 15% of it here at 901 and 3,601 tokens, forward and backward. The
    # last block's attention probabilities, when requested, always come from the dense path.
    attention_chunk: int | None = 256
    # Matmul inputs in bfloat16 with float32 accumulation and outputs (vitjax/matmul.py); None = float32.
    compute_dtype: str | None = None

    def __post_init__(self):
        if not 1 <= self.depth <= 12:
            raise ValueError(f"depth must be 1..12 for ViT-S/8, got {self.depth}")
        if self.compute_dtype not in matmul.COMPUTE_DTYPES:
            raise ValueError(f"compute_dtype must be one of {matmul.COMPUTE_DTYPES}, got {self.compute_dtype!r}")
        if self.dim % self.num_heads:
            raise ValueError(f"dim {self.dim} is not divisible by num_heads {self.num_heads}")

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads


def param_shapes(config: ViTConfig) -> dict:
    """The nested dict of parameter shapes for `config`: the single source of truth for names and shapes."""
    d, m, p = config.dim, config.mlp_dim, config.patch_size

    def dense(n_in, n_out):
        return {"kernel": (n_in, n_out), "bias": (n_out,)}

    def norm():
        return {"scale": (d,), "bias": (d,)}

    block = {
        "norm1": norm(),
        "attn": {"qkv": dense(d, 3 * d), "proj": dense(d, d)},
        "norm2": norm(),
        "mlp": {"fc1": dense(d, m), "fc2": dense(m, d)},
    }
    return {
        "cls_token": (1, 1, d),
        "pos_embed": (1, 1 + config.pos_grid**2, d),
        "patch_embed": {"proj": {"kernel": (p, p, 3, d), "bias": (d,)}},
        "blocks": {str(i): block for i in range(config.depth)},
        "norm": norm(),
    }


def param_shapes_as_arrays(config: ViTConfig) -> dict:
    """`param_shapes` as jax.ShapeDtypeStruct leaves: an abstract param tree (no memory)."""
    return jax.tree.map(
        lambda s: jax.ShapeDtypeStruct(s, jnp.float32), param_shapes(config), is_leaf=lambda x: isinstance(x, tuple)
    )


def param_count(params) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))


@functools.partial(jax.jit, static_argnums=1)
def init(key: jax.Array, config: ViTConfig) -> dict:
    """A random backbone with DINO's initialisation.

    DINO applies trunc_normal_(std=0.02, a=-2, b=2) to cls_token, pos_embed and every Linear weight (the bounds
    are absolute, i.e. +-100 std: effectively a plain normal), zero Linear biases, LayerNorm weight 1 / bias 0.
    The patch-embedding Conv2d keeps PyTorch's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias.
    """
    shapes = param_shapes(config)
    flat = flatten(shapes)
    keys = jax.random.split(key, len(flat))
    fan_in = 3 * config.patch_size**2
    bound = 1.0 / math.sqrt(fan_in)
    out = {}
    for k, (name, shape) in zip(keys, sorted(flat.items())):
        if name.startswith("patch_embed."):
            out[name] = jax.random.uniform(k, shape, jnp.float32, -bound, bound)
        elif name.endswith(".scale"):
            out[name] = jnp.ones(shape, jnp.float32)
        elif name.endswith(".bias"):
            out[name] = jnp.zeros(shape, jnp.float32)
        else:  # cls_token, pos_embed, Linear kernels
            out[name] = 0.02 * jax.random.truncated_normal(k, -2.0 / 0.02, 2.0 / 0.02, shape, jnp.float32)
    return unflatten(out)


def flatten(tree, prefix=""):
    """{"a": {"b": x}} -> {"a.b": x}: the dotted names of the DINO state_dict."""
    flat = {}
    for k, v in tree.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(flatten(v, name + "."))
        else:
            flat[name] = v
    return flat


def unflatten(flat):
    """{"a.b": x} -> {"a": {"b": x}}."""
    tree = {}
    for name, v in flat.items():
        *parents, leaf = name.split(".")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return tree


def _dense(p, x, config):
    return matmul.einsum("...i,io->...o", x, p["kernel"], precision=config.precision, dtype=config.compute_dtype) + p["bias"]


def _layer_norm(p, x, eps):
    # Biased variance, like torch.nn.LayerNorm.
    mean = jnp.mean(x, axis=-1, keepdims=True)
    xc = x - mean
    var = jnp.mean(xc * xc, axis=-1, keepdims=True)
    return xc * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def _patch_embed(p, images, config):
    """Conv2d(3, 384, kernel 8, stride 8) as a reshape and one matmul: (B, H, W, 3) -> (B, H/8, W/8, 384)."""
    b, h, w, c = images.shape
    s = config.patch_size
    x = images.reshape(b, h // s, s, w // s, s, c).transpose(0, 1, 3, 2, 4, 5)  # (B, gh, gw, 8, 8, 3)
    x = x.reshape(b, h // s, w // s, s * s * c)  # (B, gh, gw, 192), (ky, kx, c) order = kernel's HWI order
    kernel = p["kernel"].reshape(s * s * c, config.dim)
    return matmul.einsum("bhwk,kd->bhwd", x, kernel, precision=config.precision, dtype=config.compute_dtype) + p["bias"]


def _block(p, x, config, return_attention):
    """Pre-norm block: x + attn(norm1(x)), then x + mlp(norm2(x)). x: (B, N, 384)."""
    b, n, d = x.shape
    y = _layer_norm(p["norm1"], x, config.ln_eps)
    qkv = _dense(p["attn"]["qkv"], y, config)  # (B, N, 1152), laid out as (3, heads, head_dim)
    qkv = qkv.reshape(b, n, 3, config.num_heads, config.head_dim)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # each (B, N, heads, head_dim)
    out, probs = attention_lib.multi_head_attention(
        q, k, v, return_probs=return_attention is True, chunk=config.attention_chunk, precision=config.precision,
        dtype=config.compute_dtype,
    )
    if return_attention == "cls":  # only the CLS query's row, recomputed: (B, heads, 1 + N), no (N, N) matrix
        _, cls_probs = attention_lib.dense_attention(q[:, :1], k, v, return_probs=True, precision=config.precision,
                                                     dtype=config.compute_dtype)
        probs = cls_probs[:, :, 0]
    x = x + _dense(p["attn"]["proj"], out.reshape(b, n, d), config)
    y = _layer_norm(p["norm2"], x, config.ln_eps)
    y = jax.nn.gelu(_dense(p["mlp"]["fc1"], y, config), approximate=False)  # exact (erf) GELU, like nn.GELU
    x = x + _dense(p["mlp"]["fc2"], y, config)
    return x, probs


def check_image_shape(shape, config: ViTConfig):
    if len(shape) != 4 or shape[-1] != 3:
        raise ValueError(f"images must be (B, H, W, 3) NHWC, got shape {tuple(shape)}")
    h, w = shape[1], shape[2]
    s = config.patch_size
    if h % s or w % s or h == 0 or w == 0:
        raise ValueError(f"image height and width must be positive multiples of {s}, got {h}x{w}")


def pos_embed_for(params, grid: tuple[int, int], config: ViTConfig):
    """The position embedding interpolated to a (gh, gw) patch grid, (1, 1 + gh*gw, 384): what `apply` computes
    on every call unless it is given this (a robot loop at a fixed resolution computes it once)."""
    return pos_embed_lib.resize_pos_embed(params["pos_embed"], grid, config.pos_grid)


def cast_kernels(params, dtype):
    """params with every matmul kernel stored in `dtype` (biases, norms, embeddings stay float32): with
    compute_dtype="bfloat16" the per-call kernel casts then vanish (3% of a ViT-1 frame at 240 here)."""
    return {k: cast_kernels(v, dtype) if isinstance(v, dict) else (v.astype(dtype) if k == "kernel" else v)
            for k, v in params.items()}


def apply(params, images, config: ViTConfig, *, return_attention: bool | str = False, pos_embed=None):
    """Tokens after the final norm, (B, 1 + H/8 * W/8, 384); CLS first, then patches in row-major order.

    `images`: float32 (B, H, W, 3), already normalised with the ImageNet mean/std; H, W multiples of 8.
    With `return_attention=True` returns `(tokens, attn)`, attn the last block's softmax attention
    (B, heads, 1 + N, 1 + N); attention probabilities are not kept for any other block. With
    `return_attention="cls"` attn is only the CLS token's row (B, heads, 1 + N), all that attention maps need,
    and every block keeps the memory-efficient path (960x960 fits in < 2 GB). `pos_embed`: the embedding
    already resized to this grid (`pos_embed_for`), instead of interpolating params["pos_embed"] again.
    """
    check_image_shape(images.shape, config)
    b, h, w, _ = images.shape
    gh, gw = h // config.patch_size, w // config.patch_size
    x = _patch_embed(params["patch_embed"]["proj"], images, config).reshape(b, gh * gw, config.dim)
    cls = jnp.broadcast_to(params["cls_token"], (b, 1, config.dim))
    x = jnp.concatenate([cls, x], axis=1)  # (B, 1 + N, 384)
    if pos_embed is None:
        pos_embed = pos_embed_for(params, (gh, gw), config)
    if pos_embed.shape != (1, 1 + gh * gw, config.dim):
        raise ValueError(f"pos_embed has shape {tuple(pos_embed.shape)}, a {gh}x{gw} grid needs "
                         f"{(1, 1 + gh * gw, config.dim)}")
    x = x + pos_embed
    attn = None
    for i in range(config.depth):
        last = i == config.depth - 1
        x, probs = _block(params["blocks"][str(i)], x, config, return_attention if last else False)
        if probs is not None:
            attn = probs
    x = _layer_norm(params["norm"], x, config.ln_eps)
    return (x, attn) if return_attention else x


def patch_features(params, images, config: ViTConfig, *, pos_embed=None):
    """Patch tokens on their grid, CLS dropped: (B, H/8, W/8, 384)."""
    tokens = apply(params, images, config, pos_embed=pos_embed)
    b, h, w, _ = images.shape
    return tokens[:, 1:].reshape(b, h // config.patch_size, w // config.patch_size, config.dim)


def load(path):
    """(params, config) from a directory written by `python -m convert.dino_to_flax`. Needs no torch."""
    from vitjax import backbone_store  # local import: backbone_store imports this module

    return backbone_store.load(path)
