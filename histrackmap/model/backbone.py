"""Image backbone: a ResNet built from torch.nn (random init, GroupNorm) and a 3-level FPN.

`ImageBackbone(config)(images)` takes `(N_cam, 3, H, W)` normalised images and returns the PV
features `F_pv`: a list of three `(N_cam, fpn_channels, H / s, W / s)` maps for strides
s = 8, 16, 32 (ResNet stages 2, 3, 4, MapTracker's `out_indices=(1, 2, 3)`).

GroupNorm replaces BatchNorm: the network starts from random weights (no pretrained backbone) and
a batch is the cameras of one frame, too few for batch statistics that would match at inference.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from histrackmap.model.config import ModelConfig


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(groups, channels), channels)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual (ResNet-18/34)."""

    expansion = 1

    def __init__(self, in_channels: int, width: int, stride: int, groups: int) -> None:
        super().__init__()
        out_channels = width * self.expansion
        self.conv1 = nn.Conv2d(in_channels, width, 3, stride, 1, bias=False)
        self.norm1 = _norm(width, groups)
        self.conv2 = nn.Conv2d(width, out_channels, 3, 1, 1, bias=False)
        self.norm2 = _norm(out_channels, groups)
        self.shortcut = _shortcut(in_channels, out_channels, stride, groups)

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return F.relu(out + self.shortcut(x))


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (strided) -> 1x1 with 4x expansion and a residual (ResNet-50/101)."""

    expansion = 4

    def __init__(self, in_channels: int, width: int, stride: int, groups: int) -> None:
        super().__init__()
        out_channels = width * self.expansion
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.norm1 = _norm(width, groups)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.norm2 = _norm(width, groups)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.norm3 = _norm(out_channels, groups)
        self.shortcut = _shortcut(in_channels, out_channels, stride, groups)

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = F.relu(self.norm2(self.conv2(out)))
        out = self.norm3(self.conv3(out))
        return F.relu(out + self.shortcut(x))


def _shortcut(in_channels: int, out_channels: int, stride: int, groups: int) -> nn.Module:
    if stride == 1 and in_channels == out_channels:
        return nn.Identity()
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), _norm(out_channels, groups))


class ResNet(nn.Module):
    """Stem (7x7 stride 2 + max pool) and four stages at strides 4, 8, 16, 32; returns stages 2..4."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        block = Bottleneck if config.backbone_bottleneck else BasicBlock
        groups = config.norm_groups
        stem = config.backbone_stem_channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, stem, 7, 2, 3, bias=False), _norm(stem, groups), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        stages = []
        in_channels = stem
        for index, (depth, width) in enumerate(zip(config.backbone_depths, config.backbone_widths)):
            stride = 1 if index == 0 else 2
            blocks = []
            for block_index in range(depth):
                blocks.append(block(in_channels, width, stride if block_index == 0 else 1, groups))
                in_channels = width * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self._init_weights()

    def _init_weights(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
        # Zero the last norm of each residual branch: every block starts as the identity.
        for module in self.modules():
            if isinstance(module, Bottleneck):
                nn.init.zeros_(module.norm3.weight)
            elif isinstance(module, BasicBlock):
                nn.init.zeros_(module.norm2.weight)

    def forward(self, images: Tensor) -> list[Tensor]:
        x = self.stem(images)
        outputs = []
        for index, stage in enumerate(self.stages):
            x = stage(x)
            if index >= 1:
                outputs.append(x)
        return outputs


class FPN(nn.Module):
    """Top-down feature pyramid: lateral 1x1, nearest upsampling and sum, 3x3 output convs."""

    def __init__(self, in_channels: tuple[int, ...], out_channels: int, groups: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.output = nn.ModuleList(
            nn.Sequential(nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False), _norm(out_channels, groups))
            for _ in in_channels)

    def forward(self, features: list[Tensor]) -> list[Tensor]:
        laterals = [conv(x) for conv, x in zip(self.lateral, features)]
        for index in range(len(laterals) - 1, 0, -1):
            laterals[index - 1] = laterals[index - 1] + F.interpolate(
                laterals[index], size=laterals[index - 1].shape[-2:], mode="nearest")
        return [conv(x) for conv, x in zip(self.output, laterals)]


class ImageBackbone(nn.Module):
    """ResNet + FPN: `(N_cam, 3, H, W)` -> three `(N_cam, fpn_channels, h_l, w_l)` PV feature maps."""

    STRIDES = (8, 16, 32)

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.resnet = ResNet(config)
        self.fpn = FPN(config.backbone_out_channels, config.fpn_channels, config.norm_groups)

    def forward(self, images: Tensor) -> list[Tensor]:
        return self.fpn(self.resnet(images))


def feature_shapes(config: ModelConfig) -> list[tuple[int, int]]:
    """(h, w) of each PV level for the configured image size."""
    return [(config.image_height // s, config.image_width // s) for s in ImageBackbone.STRIDES]


def count_parameters(module: nn.Module) -> int:
    return int(sum(p.numel() for p in module.parameters()))


__all__ = ["BasicBlock", "Bottleneck", "FPN", "ImageBackbone", "ResNet", "count_parameters", "feature_shapes"]
