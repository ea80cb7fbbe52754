"""ResNet-18/34/50 (torchvision, eval-mode BN) and the SparseDrive-style FPN.

torchvision's ResNet uses mmdet's names (`conv1`, `bn1`, `layer{1..4}.{b}.conv{1,2,3}`,
`.bn{1,2,3}`, `.downsample.{0,1}`) and puts the stride in `conv2` of the Bottleneck (mmdet's
"pytorch" style), so the state dict maps one to one. `fc`/`avgpool` are removed.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.resnet import BasicBlock, Bottleneck, ResNet

STAGES = {18: (BasicBlock, [2, 2, 2, 2]), 34: (BasicBlock, [3, 4, 6, 3]), 50: (Bottleneck, [3, 4, 6, 3])}


def stage_channels(depth: int) -> list[int]:
    return [64, 128, 256, 512] if depth < 50 else [256, 512, 1024, 2048]


class Backbone(nn.Module):
    """ResNet returning C2..C5."""

    def __init__(self, depth: int):
        super().__init__()
        block, layers = STAGES[depth]
        net = ResNet(block, layers)
        net.fc = None
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c2, c3, c4, c5]


class ConvModule(nn.Module):
    """mmcv ConvModule without norm/activation: `.conv` with bias."""

    def __init__(self, cin: int, cout: int, k: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, padding=k // 2, bias=True)

    def forward(self, x):
        return self.conv(x)


class Fpn(nn.Module):
    """mmdet FPN, 4 inputs -> 4 outputs, 1x1 laterals (bias), nearest top-down add, 3x3 outputs (bias)."""

    def __init__(self, in_channels: list[int], out: int):
        super().__init__()
        self.lateral_convs = nn.ModuleList([ConvModule(c, out, 1) for c in in_channels])
        self.fpn_convs = nn.ModuleList([ConvModule(out, out, 3) for _ in in_channels])

    def forward(self, feats):
        lat = [conv(f) for conv, f in zip(self.lateral_convs, feats)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[2:], mode="nearest")
        return [conv(x) for conv, x in zip(self.fpn_convs, lat)]
