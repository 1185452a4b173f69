"""Loss terms by hand, and the track-query supervision rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import DecoderOutput
from histrackmap.model.losses import LossConfig, dice_loss, frame_loss, sigmoid_focal_loss, track_assignment
from histrackmap.model.targets import build_targets


def test_focal_and_dice_by_hand() -> None:
    logits = torch.tensor([0.0, 2.0])
    targets = torch.tensor([1.0, 0.0])
    p1 = 1 / (1 + np.exp(-2.0))
    expected = [0.25 * 0.5 ** 2 * np.log(2.0), 0.75 * p1 ** 2 * -np.log(1 - p1)]
    assert torch.allclose(sigmoid_focal_loss(logits, targets, 0.25, 2.0), torch.tensor(expected, dtype=torch.float32))
    # dice of p = 0.5 everywhere on 4 pixels, 1 of them positive: 1 - (2 * 0.5 + 1) / (2 + 1 + 1)
    assert abs(dice_loss(torch.zeros(1, 2, 2), torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])).item() - 0.5) < 1e-6


def _targets(config: ModelConfig):
    lines = [np.array([[-20.0, 0.0], [20.0, 0.0]]), np.array([[-20.0, 6.0], [20.0, 6.0]])]
    return build_targets(config, lines, np.array([1, 2]), np.array([7, 9]))


def test_targets_are_resampled_normalised_and_rasterised(config: ModelConfig) -> None:
    targets = _targets(config)
    assert targets.points.shape == (2, config.num_points, 2)
    assert torch.allclose(targets.points[0, 0], torch.tensor([10.0 / 60.0, 0.5]))
    assert torch.allclose(targets.points[0, :, 0], torch.linspace(10 / 60, 50 / 60, config.num_points), atol=1e-6)
    assert targets.closed.tolist() == [False, False]
    assert targets.seg.shape == (3, 20, 40)
    assert targets.seg[1].sum() > 0 and targets.seg[2].sum() > 0 and targets.seg[0].sum() == 0


def test_track_queries_follow_their_gt_instance() -> None:
    targets = build_targets(ModelConfig.tiny(), [np.array([[0.0, 0.0], [5.0, 0.0]])] * 3, np.array([1, 1, 2]),
                            np.array([4, 7, -1]))
    rows, gts = track_assignment(np.array([7, 5, -1, 4]), targets)
    assert rows.tolist() == [0, 3] and gts.tolist() == [1, 0]  # id 5 vanished, -1 follows nothing


def test_perfect_predictions_cost_only_the_negatives(config: ModelConfig) -> None:
    config = dataclasses.replace(config, num_queries=3)
    targets = _targets(config)
    points = torch.stack([targets.points[1], torch.full((config.num_points, 2), 0.5), targets.points[0].flip(0)])
    logits = torch.full((3, 3), -20.0)
    logits[0, 2] = logits[2, 1] = 20.0
    decoder = DecoderOutput(points=points[None], logits=logits[None], queries=torch.zeros(3, 4))
    result = frame_loss(decoder, None, 3, np.zeros(0, dtype=np.int64), targets, LossConfig())
    assert result.parts["points"] < 1e-6 and result.parts["class"] < 1e-6
    assert sorted(zip(result.assignment.query_index.tolist(), result.assignment.gt_index.tolist())) == [(0, 1), (2, 0)]
    # a track query following GT id 9 takes GT 1 away from the detection queries
    tracked = DecoderOutput(points=torch.cat([points, targets.points[1:2]])[None],
                            logits=torch.cat([logits, logits[:1]])[None], queries=torch.zeros(4, 4))
    result = frame_loss(tracked, None, 3, np.array([9]), targets, LossConfig())
    assert sorted(zip(result.assignment.query_index.tolist(), result.assignment.gt_index.tolist())) == [(2, 0), (3, 1)]
    assert result.parts["class"] > 1.0  # query 0 still says "boundary" but is now a negative
