"""A PyTorch ViT-S/8 written from the official DINO code (facebookresearch/dino, vision_transformer.py): the
ground truth our JAX model must match.

Module and parameter names reproduce DINO's state_dict exactly (cls_token, pos_embed, patch_embed.proj,
blocks.<i>.{norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2}, norm). Input is NCHW, normalised.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class PatchEmbed(nn.Module):
    def __init__(self, patch=8, dim=384):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x):  # (B, 3, H, W) -> (B, N, 384)
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim=384, heads=6):
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, heads, N, 64)
        attn = ((q @ k.transpose(-2, -1)) * self.scale).softmax(dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(b, n, d)), attn


class Mlp(nn.Module):
    def __init__(self, dim=384, hidden=1536):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()  # exact erf GELU
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim=384, heads=6, hidden=1536):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, hidden)

    def forward(self, x):
        y, attn = self.attn(self.norm1(x))
        x = x + y
        return x + self.mlp(self.norm2(x)), attn


class VisionTransformer(nn.Module):
    def __init__(self, depth=12, patch=8, dim=384, heads=6, hidden=1536, grid=28):
        super().__init__()
        self.patch = patch
        self.patch_embed = PatchEmbed(patch, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.blocks = nn.ModuleList([Block(dim, heads, hidden) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_encoding(self, npatch, h, w):
        n = self.pos_embed.shape[1] - 1
        if npatch == n and h == w:
            return self.pos_embed
        s = int(math.sqrt(n))
        h0, w0 = h // self.patch + 0.1, w // self.patch + 0.1
        d = self.pos_embed.shape[-1]
        patch = self.pos_embed[:, 1:].reshape(1, s, s, d).permute(0, 3, 1, 2)
        patch = F.interpolate(patch, scale_factor=(h0 / s, w0 / s), mode="bicubic")
        assert patch.shape[-2:] == (int(h0), int(w0))
        patch = patch.permute(0, 2, 3, 1).reshape(1, -1, d)
        return torch.cat([self.pos_embed[:, :1], patch], dim=1)

    def forward(self, x, n_blocks=None):
        """Tokens after the final norm, (B, 1+N, 384), and the last used block's attention (B, 6, 1+N, 1+N)."""
        b, _, h, w = x.shape
        x = self.patch_embed(x)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_encoding(x.shape[1] - 1, h, w)
        attn = None
        for blk in self.blocks[: n_blocks or len(self.blocks)]:
            x, attn = blk(x)
        return self.norm(x), attn


def head_from_params(head_params: dict) -> nn.Sequential:
    """The authors' nn.Sequential head holding the weights of a vitjax head's params ({"0": {kernel (in, out),
    bias}, "2": ..., ...}: Linear weight = kernel transposed)."""
    names = sorted(head_params, key=int)
    widths = [np.asarray(head_params[names[0]]["kernel"]).shape[0]]
    widths += [np.asarray(head_params[n]["kernel"]).shape[1] for n in names]
    head = mlp_head(widths)
    linear = [m for m in head if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for lin, name in zip(linear, names):
            lin.weight.copy_(torch.from_numpy(np.asarray(head_params[name]["kernel"]).T.copy()))
            lin.bias.copy_(torch.from_numpy(np.array(head_params[name]["bias"])))
    return head


def mlp_head(widths) -> nn.Sequential:
    """The authors' patch head for layer widths (in, hidden..., C), e.g. `vitjax.heads.HeadConfig().widths`:
    Linear, then ReLU + Linear per further layer, then LogSoftmax (Linear indices 0, 2, 4 as vitjax.heads)."""
    layers = [nn.Linear(widths[0], widths[1])]
    for a, b in zip(widths[1:-1], widths[2:]):
        layers += [nn.ReLU(), nn.Linear(a, b)]
    return nn.Sequential(*layers, nn.LogSoftmax(-1))


def random_reference(depth=12, seed=0, qkv_std=0.06) -> VisionTransformer:
    """DINO-shaped model with weights that make parity meaningful: non-trivial LayerNorm affines, non-zero
    biases, and qkv weights large enough that attention is far from uniform (std 0.06: logits of std ~2;
    std 0.1: nearly one-hot rows, where float32 itself loses digits, see test_vit.py)."""
    g = torch.Generator().manual_seed(seed)
    model = VisionTransformer(depth=depth)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=g))
            elif name.endswith("bias"):
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
            elif "qkv" in name:
                p.copy_(qkv_std * torch.randn(p.shape, generator=g))
            elif name in ("pos_embed", "cls_token"):
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.04 * torch.randn(p.shape, generator=g))
    return model.eval()
