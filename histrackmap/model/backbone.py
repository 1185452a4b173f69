"""Image backbone: a ResNet built from torch.nn (random init, GroupNorm) and a 3-level FPN.

`ImageBackbone(config)(images)` takes `(N_cam, 3, H, W)` normalised images and returns the PV
features `F_pv`: a list of three `(N_cam, fpn_channels, H / s, W / s)` maps for strides
s = 8, 16, 32 (ResNet stages 2, 3, 4, MapTracker's `out_indices=(1, 2, 3)`).

GroupNorm replaces BatchNorm when the network starts from random weights (`backbone_norm="group"`):
a batch is the cameras of one frame, too few for batch statistics that would match at inference.
A backbone initialised from ImageNet weights (`histrackmap.model.pretrained`, `--backbone-weights`)
keeps their statistics in frozen batch norms (`backbone_norm="frozen_batch"`), as MapTracker's
frozen-BN ResNet-50 does.
"""

from __future__ import annotations

import torch.nn.functional as F
from collections.abc import Callable

import torch
from torch import Tensor, nn

from histrackmap.model.config import ModelConfig

Norm = Callable[[int], nn.Module]


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(groups, channels), channels)


class FrozenBatchNorm2d(nn.Module):
    """Batch norm with fixed statistics and affine terms (buffers, not parameters): pretrained weights."""

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(channels))
        self.register_buffer("bias", torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: Tensor) -> Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


def backbone_norm(config: ModelConfig) -> Norm:
    """The ResNet's norm layer: GroupNorm (from scratch) or frozen batch norm (pretrained)."""
    if config.backbone_norm == "frozen_batch":
        return FrozenBatchNorm2d
    return lambda channels: _norm(channels, config.norm_groups)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual (ResNet-18/34)."""

    expansion = 1

    def __init__(self, in_channels: int, width: int, stride: int, norm: Norm) -> None:
        super().__init__()
        out_channels = width * self.expansion
        self.conv1 = nn.Conv2d(in_channels, width, 3, stride, 1, bias=False)
        self.norm1 = norm(width)
        self.conv2 = nn.Conv2d(width, out_channels, 3, 1, 1, bias=False)
        self.norm2 = norm(out_channels)
        self.shortcut = _shortcut(in_channels, out_channels, stride, norm)

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return F.relu(out + self.shortcut(x))


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (strided) -> 1x1 with 4x expansion and a residual (ResNet-50/101)."""

    expansion = 4

    def __init__(self, in_channels: int, width: int, stride: int, norm: Norm) -> None:
        super().__init__()
        out_channels = width * self.expansion
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.norm1 = norm(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.norm2 = norm(width)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.norm3 = norm(out_channels)
        self.shortcut = _shortcut(in_channels, out_channels, stride, norm)

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = F.relu(self.norm2(self.conv2(out)))
        out = self.norm3(self.conv3(out))
        return F.relu(out + self.shortcut(x))


def _shortcut(in_channels: int, out_channels: int, stride: int, norm: Norm) -> nn.Module:
    if stride == 1 and in_channels == out_channels:
        return nn.Identity()
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), norm(out_channels))


class ResNet(nn.Module):
    """Stem (7x7 stride 2 + max pool) and four stages at strides 4, 8, 16, 32; returns stages 2..4."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        block = Bottleneck if config.backbone_bottleneck else BasicBlock
        norm = backbone_norm(config)
        stem = config.backbone_stem_channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, stem, 7, 2, 3, bias=False), norm(stem), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        stages = []
        in_channels = stem
        for index, (depth, width) in enumerate(zip(config.backbone_depths, config.backbone_widths)):
            stride = 1 if index == 0 else 2
            blocks = []
            for block_index in range(depth):
                blocks.append(block(in_channels, width, stride if block_index == 0 else 1, norm))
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
        # The stem runs channels-last: its 7x7 convolution of 3 channels and the max pool are 2-10x
        # faster so on a CPU (oneDNN); the stages, faster in the default layout, get it back.
        x = self.stem(images.contiguous(memory_format=torch.channels_last)).contiguous()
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


__all__ = ["BasicBlock", "Bottleneck", "FPN", "FrozenBatchNorm2d", "ImageBackbone", "ResNet", "backbone_norm",
           "count_parameters", "feature_shapes"]
