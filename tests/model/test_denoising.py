"""Polyline denoising groups: the noised queries, their assignment, the attention mask and the loss by hand."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import DecoderOutput, MapDecoder
from histrackmap.model.denoising import group_mask, noised_queries
from histrackmap.training.losses import LossConfig, denoise_loss
from histrackmap.training.targets import build_targets
from histrackmap.types import Roi

ROI = Roi(60.0, 30.0)


def _gt() -> tuple[torch.Tensor, torch.Tensor]:
    points = torch.tensor([[[0.2, 0.5], [0.5, 0.5], [0.8, 0.5]],
                           [[0.3, 0.2], [0.3, 0.4], [0.3, 0.6]]])
    return points, torch.tensor([1, 2])


def test_noiseless_groups_copy_the_gt_and_assign_it_without_matching() -> None:
    points, classes = _gt()
    dn = noised_queries(points, classes, 2, 0.0, 0.0, 0.0, ROI, np.random.default_rng(0))
    assert len(dn) == 4
    assert torch.allclose(dn.references, torch.cat([points, points]))
    assert dn.gt_index.tolist() == [0, 1, 0, 1]  # query k reconstructs GT k mod G
    assert dn.group.tolist() == [1, 1, 2, 2]
    assert dn.class_ids.tolist() == [1, 2, 1, 2]


def test_a_shift_moves_the_whole_polyline_within_its_bound() -> None:
    points, classes = _gt()
    dn = noised_queries(points, classes, 3, 1.5, 0.0, 0.0, ROI, np.random.default_rng(1))
    offset = dn.references - points.repeat(3, 1, 1)
    assert torch.allclose(offset, offset[:, :1].expand_as(offset), atol=1e-6)  # one shift per polyline
    # the same draws: uniform(-1.5, 1.5) m per axis, in ROI units (60 m along x, 30 m along y)
    expected = np.random.default_rng(1).uniform(-1.5, 1.5, size=(6, 1, 2)) / np.array([60.0, 30.0])
    assert np.allclose(offset[:, :1].numpy(), expected, atol=1e-6)


def test_label_noise_always_picks_another_class() -> None:
    points, classes = _gt()
    dn = noised_queries(points, classes, 50, 0.0, 0.0, 1.0, ROI, np.random.default_rng(2))
    original = classes.repeat(50)
    assert (dn.class_ids != original).all()
    assert set(dn.class_ids.tolist()) <= {0, 1, 2}


def test_group_mask_by_hand() -> None:
    mask = group_mask(torch.tensor([0, 0, 1, 1, 2]))
    expected = [[0, 0, 1, 1, 1], [0, 0, 1, 1, 1], [1, 1, 0, 0, 1], [1, 1, 0, 0, 1], [1, 1, 1, 1, 0]]
    assert mask.int().tolist() == expected


def test_denoising_queries_do_not_change_the_matching_queries() -> None:
    config = dataclasses.replace(ModelConfig.tiny(), denoise_groups=2)
    torch.manual_seed(0)
    decoder = MapDecoder(config).eval()
    bev = torch.randn(config.bev_channels, *config.bev_shape)
    tracks = torch.randn(3, config.decoder_channels), torch.rand(3, config.num_points, 2)
    targets = build_targets(config, [np.array([[-20.0, 0.0], [20.0, 0.0]]), np.array([[-5.0, -8.0], [5.0, 8.0]])],
                            np.array([1, 2]))
    dn = noised_queries(targets.points, targets.class_ids, 2, 1.5, 0.5, 0.2, config.roi, np.random.default_rng(0))
    with torch.no_grad():
        plain = decoder(bev, *tracks)
        with_dn = decoder(bev, *tracks, denoise=dn)
    assert plain.dn_points is None
    assert with_dn.dn_points is not None and with_dn.dn_points.shape == (config.decoder_layers, 4, config.num_points, 2)
    assert torch.allclose(plain.points, with_dn.points, atol=1e-5)
    assert torch.allclose(plain.logits, with_dn.logits, atol=1e-5)


def test_denoise_loss_by_hand() -> None:
    # 2 denoising queries (GT 0 and 1), one layer, logits 0: per query the focal loss of its class
    # (0.25 * 0.5^2 ln 2) and of the 2 others (0.75 * 0.5^2 ln 2 each) = 0.4375 ln 2; points 0.01 off in u
    # at every point: mean per-point L1 0.01. (5 * 2 * 0.4375 ln 2 + 50 * 2 * 0.01) / 2 queries
    config = ModelConfig.tiny()
    targets = build_targets(config, [np.array([[-20.0, 0.0], [20.0, 0.0]]), np.array([[-5.0, -8.0], [5.0, 8.0]])],
                            np.array([1, 2]))
    dn_points = (targets.points + torch.tensor([0.01, 0.0]))[None]
    decoder = DecoderOutput(points=torch.zeros(1, 0, config.num_points, 2), logits=torch.zeros(1, 0, 3),
                            queries=torch.zeros(0, 4), dn_points=dn_points, dn_logits=torch.zeros(1, 2, 3),
                            dn_gt_index=torch.tensor([0, 1]))
    expected = (5.0 * 2 * 0.4375 * math.log(2.0) + 50.0 * 2 * 0.01) / 2
    assert abs(denoise_loss(decoder, targets, LossConfig()).item() - expected) < 1e-5
