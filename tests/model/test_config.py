"""ModelConfig presets, validation and the JSON round trip."""

from __future__ import annotations

import dataclasses
import json

import pytest

from histrackmap.model.config import ModelConfig
from histrackmap.types import ROI_100X50


def test_paper_preset_has_the_published_sizes() -> None:
    config = ModelConfig.paper()
    assert config.bev_shape == (50, 100)  # 60x30 m at 0.6 m
    assert (config.num_queries, config.num_points, config.decoder_channels) == (100, 20, 512)
    assert (config.decoder_layers, config.bev_layers, len(config.pillar_heights_m)) == (6, 2, 4)
    assert (config.bev_channels, config.fpn_channels, config.bev_points_per_level) == (256, 256, 8)
    assert (config.tau_det, config.tau_track, config.tau_map, config.decay_lambda) == (0.4, 0.5, 0.5, 0.95)
    assert config.backbone_depths == (3, 4, 6, 3) and config.backbone_bottleneck
    assert config.backbone_out_channels == (512, 1024, 2048)
    assert ModelConfig.paper(ROI_100X50).bev_shape == (100, 200)  # 0.5 m cells


def test_tiny_is_the_same_network_smaller() -> None:
    tiny, paper = ModelConfig.tiny(), ModelConfig.paper()
    assert tiny.bev_shape == (25, 50)
    assert tiny.num_queries == paper.num_queries == 100  # local cross-attention: as many queries as the paper
    assert tiny.decoder_channels < paper.decoder_channels and tiny.decoder_layers < paper.decoder_layers
    assert (tiny.tau_det, tiny.tau_track, tiny.tau_map, tiny.num_points) == (0.4, 0.5, 0.5, 20)
    assert ModelConfig.tiny(ROI_100X50).bev_shape == (50, 100)  # 1 m cells


@pytest.mark.parametrize("config", [ModelConfig.tiny(), ModelConfig.paper()])
def test_json_round_trip(config: ModelConfig) -> None:
    assert ModelConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


@pytest.mark.parametrize("change, message", [
    ({"image_width": 100}, "multiple of 32"),
    ({"bev_cell_m": 0.7}, "whole number"),
    ({"decoder_channels": 30}, "divisible"),
    ({"tau_det": 1.5}, "tau_det"),
    ({"num_classes": 4}, "num_classes"),
])
def test_bad_values_are_refused(change: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(ModelConfig.tiny(), **change)


def test_unknown_keys_are_refused() -> None:
    data = ModelConfig.tiny().to_dict() | {"motion_mlp": True}
    with pytest.raises(ValueError, match="motion_mlp"):
        ModelConfig.from_dict(data)
