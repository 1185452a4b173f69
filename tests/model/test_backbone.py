"""ResNet + FPN: shapes per level, and ResNet-50's parameter count as published."""

from __future__ import annotations

import torch

from histrackmap.model.backbone import ImageBackbone, ResNet, count_parameters, feature_shapes
from histrackmap.model.config import ModelConfig


def test_three_fpn_levels_at_strides_8_16_32(config: ModelConfig) -> None:
    backbone = ImageBackbone(config)
    features = backbone(torch.randn(2, 3, config.image_height, config.image_width))
    assert [tuple(f.shape) for f in features] == [(2, config.fpn_channels, h, w) for h, w in feature_shapes(config)]
    assert feature_shapes(config) == [(4, 8), (2, 4), (1, 2)]  # 32x64 images


def test_paper_resnet_is_resnet50() -> None:
    # torchvision's resnet50 has 25,557,032 parameters, of which the 1000-way fc has 2048 * 1000 + 1000;
    # GroupNorm has the same affine parameters as BatchNorm.
    assert count_parameters(ResNet(ModelConfig.paper())) == 25_557_032 - 2_049_000


def test_each_block_starts_as_identity_on_its_residual(config: ModelConfig) -> None:
    # Zero-initialised last norm: a block without a projection shortcut passes relu(x) through.
    resnet = ResNet(config)
    block = resnet.stages[0][0]
    x = torch.rand(1, config.backbone_stem_channels, 8, 8)
    assert torch.equal(block(x), torch.relu(x))
