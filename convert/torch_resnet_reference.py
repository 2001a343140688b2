"""PyTorch reference for the CNN backbones: torchvision's ResNet-50 architecture, written out (torchvision is not
a dependency), with its state_dict names, so that a DINO ResNet-50 checkpoint loads into it unchanged.

    model = ResNet50Cut("cnn24")                   # or "cnn32"
    model.load_state_dict(dino_state_dict, strict=False)   # the cut's keys; DINO's file has all four layers
    features = model(images)                       # (B, 512, H/8, W/8), eval mode

`resnet50_state_dict` builds a whole ResNet-50 state_dict in DINO's format (conv1 ... layer4, no fc) with
random weights and non-trivial BatchNorm statistics: the stand-in that tests and `convert.random_dino` write.
"""

from __future__ import annotations

import torch
from torch import nn

from vitjax.resnet import CUT_BLOCKS, RESNET50_LAYERS


class Bottleneck(nn.Module):
    def __init__(self, cin, width, stride):
        super().__init__()
        out = width * 4
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU()
        self.downsample = None
        if stride != 1 or cin != out:
            self.downsample = nn.Sequential(nn.Conv2d(cin, out, 1, stride, bias=False), nn.BatchNorm2d(out))

    def forward(self, x, final_relu=True):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y)) + (x if self.downsample is None else self.downsample(x))
        return self.relu(y) if final_relu else y


class ResNet50Cut(nn.Module):
    """The paper's cuts of a torchvision ResNet-50 (cnn24, cnn32: vitjax/resnet.py): features (B, 512, H/8, W/8)."""

    def __init__(self, arch: str = "cnn24"):
        super().__init__()
        self.arch = arch
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU()
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        self.layer_names = []
        for name, width, stride, _ in RESNET50_LAYERS:
            if name not in CUT_BLOCKS[arch]:
                break
            blocks = [Bottleneck(cin if i == 0 else width * 4, width, stride if i == 0 else 1)
                      for i in range(CUT_BLOCKS[arch][name])]
            setattr(self, name, nn.Sequential(*blocks))
            self.layer_names.append(name)
            cin = width * 4
        if arch == "cnn32":
            self.upsample = nn.ConvTranspose2d(1024, 512, 1, stride=2, output_padding=1)
            self.refine = nn.Conv2d(512, 512, 3, padding=1)

    def forward(self, x):  # (B, 3, H, W) -> (B, 512, H/8, W/8)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for li, name in enumerate(self.layer_names):
            blocks = list(getattr(self, name))
            for i, blk in enumerate(blocks):
                x = blk(x, final_relu=not (li == len(self.layer_names) - 1 and i == len(blocks) - 1))
        if self.arch == "cnn32":
            x = self.refine(self.relu(self.upsample(x)))
        return x


def resnet50_state_dict(seed: int = 0) -> dict:
    """A full ResNet-50 backbone state_dict in DINO's format (torchvision names, fc removed) with weights that
    make parity meaningful: He-scaled convs, BatchNorm affines around 1 / 0 (0.3 / 0 closing each residual
    branch) and running statistics far from (0, 1), so eval-mode BatchNorm is not an identity."""
    g = torch.Generator().manual_seed(seed)
    sd = {}

    def conv(name, cout, cin, k):
        sd[f"{name}.weight"] = torch.randn(cout, cin, k, k, generator=g) * (2.0 / (cin * k * k)) ** 0.5

    def bn(name, c, scale=1.0):
        sd[f"{name}.weight"] = scale * (1.0 + 0.2 * torch.randn(c, generator=g))
        sd[f"{name}.bias"] = 0.1 * torch.randn(c, generator=g)
        sd[f"{name}.running_mean"] = 0.3 * torch.randn(c, generator=g)
        sd[f"{name}.running_var"] = 0.5 + torch.rand(c, generator=g)
        sd[f"{name}.num_batches_tracked"] = torch.tensor(1000, dtype=torch.int64)

    conv("conv1", 64, 3, 7)
    bn("bn1", 64)
    cin = 64
    for layer, width, _, blocks in RESNET50_LAYERS:
        for i in range(blocks):
            p = f"{layer}.{i}"
            conv(f"{p}.conv1", width, cin if i == 0 else width * 4, 1)
            bn(f"{p}.bn1", width)
            conv(f"{p}.conv2", width, width, 3)
            bn(f"{p}.bn2", width)
            conv(f"{p}.conv3", width * 4, width, 1)
            bn(f"{p}.bn3", width * 4, 0.3)  # residual branches scaled down (as trained ResNets end up), so
            # features stay O(1-10) through 9 bottlenecks instead of growing into the hundreds
            if i == 0:
                conv(f"{p}.downsample.0", width * 4, cin, 1)
                bn(f"{p}.downsample.1", width * 4)
        cin = width * 4
    return sd
