"""The networks nav.bench times, the four backbones of the paper's Table I, each with the authors' MLP head over
the project's classes: a ViT-S/8 cut to N blocks (`1`, `3`, ...) or a DINO ResNet-50 cut (`cnn24`, `cnn32`).

    model = bench_models.parse("cnn24")            # or "3": the ViT with 3 blocks
    bench_models.label(model)                      # "CNN (24 layers)", as the paper's Table I names it
    bench_models.model_flops(model, 240)           # 2 x multiply-adds of one forward at 240 x 240
    backbone, head = bench_models.torch_network(model)   # the PyTorch reference modules, seed 0

Both families give (R/8)^2 patch features into the same head, so the rest of a per-frame pipeline (resize,
normalise, argmax, controller) is the same for all four.
"""

from __future__ import annotations

from vitjax import heads, resnet, segmenter, vit
from vitjax.classes import CLASS_NAMES
from vitjax.resolution import PATCH

CNN_LABELS = {"cnn24": "CNN (24 layers)", "cnn32": "CNN (32 layers) + ConvT"}  # the paper's row names


def parse(token) -> int | str:
    """A model token: a ViT depth (int or digits) or a CNN arch; ValueError naming it otherwise."""
    if isinstance(token, int) or str(token).isdigit():
        depth = int(token)
        if not 1 <= depth <= 12:
            raise ValueError(f"a ViT depth must be 1..12, got {depth}")
        return depth
    if token not in resnet.ARCHS:
        raise ValueError(f"unknown model {token!r}: a ViT depth 1..12 or one of {resnet.ARCHS}")
    return token


def is_vit(model) -> bool:
    return isinstance(model, int)


def label(model) -> str:
    return f"ViT {model} block{'s' if model > 1 else ''}" if is_vit(model) else CNN_LABELS[model]


def backbone_config(model):
    return vit.ViTConfig(depth=model) if is_vit(model) else resnet.ResNetConfig(model)


def head_config(model) -> heads.HeadConfig:
    return heads.HeadConfig("mlp", len(CLASS_NAMES), dim=backbone_config(model).dim)


def segmenter_config(model) -> segmenter.SegmenterConfig:
    return segmenter.SegmenterConfig(backbone_config(model), head_config(model))


def _conv(h: int, w: int, k: int, cin: int, cout: int) -> int:
    return 2 * h * w * k * k * cin * cout


def _cnn_flops(arch: str, r: int) -> int:
    """Convolutions of the cut at R x R (BatchNorm, ReLU, pooling and the residual adds are not counted)."""
    side = r // 2  # conv1 is stride 2, then the 3x3 max pool another 2
    total = _conv(side, side, 7, 3, resnet.STEM_CHANNELS)
    side //= 2
    cin = resnet.STEM_CHANNELS
    for _, width, stride, blocks in resnet.ResNetConfig(arch).layers:
        for i in range(blocks):
            s = stride if i == 0 else 1
            out = side // s  # torchvision v1.5: the stride sits on the 3x3 conv (and the projection)
            total += _conv(side, side, 1, cin, width) + _conv(out, out, 3, width, width)
            total += _conv(out, out, 1, width, width * resnet.EXPANSION)
            if i == 0:
                total += _conv(out, out, 1, cin, width * resnet.EXPANSION)  # downsample.0
            cin, side = width * resnet.EXPANSION, out
    if arch == "cnn32":  # the 1x1 transposed conv on the stride-16 map, then the 3x3 refine at stride 8
        total += _conv(side, side, 1, cin, resnet.FEATURE_DIM) + _conv(2 * side, 2 * side, 3, resnet.FEATURE_DIM,
                                                                       resnet.FEATURE_DIM)
    return total


def _vit_flops(depth: int, r: int) -> int:
    v = vit.ViTConfig(depth=depth)
    n = 1 + (r // v.patch_size) ** 2
    d, m = v.dim, v.mlp_dim
    per_block = 2 * n * d * 3 * d + 2 * 2 * n * n * d + 2 * n * d * d + 2 * 2 * n * d * m
    return 2 * (n - 1) * 3 * v.patch_size**2 * d + depth * per_block  # patch embedding: 3 * 8 * 8 in


def model_flops(model, r: int) -> float:
    """Multiply-adds x 2 of one forward (backbone + MLP head) at R x R."""
    widths = head_config(model).widths
    head = 2 * (r // PATCH) ** 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:]))
    return (_vit_flops(model, r) if is_vit(model) else _cnn_flops(model, r)) + head


def torch_network(model):
    """(backbone, head) PyTorch reference modules in eval mode, built after torch.manual_seed(0) (every peer of
    a row builds the same weights this way)."""
    import torch

    from convert.torch_reference import VisionTransformer, mlp_head
    from convert.torch_resnet_reference import ResNet50Cut

    torch.manual_seed(0)
    backbone = VisionTransformer(depth=model) if is_vit(model) else ResNet50Cut(model)
    return backbone.eval(), mlp_head(head_config(model).widths).eval()


def torch_patch_features(model, backbone, x):
    """(1, 3, R, R) -> (N, D) patch features of one image, N = (R/8)^2 in row-major order (the ViT's tokens
    without CLS; the CNN's stride-8 map, channels last)."""
    if is_vit(model):
        tokens, _ = backbone(x)
        return tokens[0, 1:]
    feats = backbone(x)[0]  # (D, R/8, R/8)
    return feats.permute(1, 2, 0).reshape(-1, feats.shape[0])
