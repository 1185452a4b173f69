"""Loss terms by hand, and the track-query supervision rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import DecoderOutput
from histrackmap.training.losses import LossConfig, dice_loss, frame_loss, sigmoid_focal_loss, track_assignment
from histrackmap.training.targets import build_targets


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


def test_a_track_farther_than_the_gate_lets_its_instance_go(config: ModelConfig) -> None:
    """GT 0 (track 7) and GT 1 (track 9); queries: detection 0 exactly on GT 1, track 0 (follows 7) = GT 0
    moved 0.02 in v (point distance 0.02), track 1 (follows 9) = GT 1 moved 0.1 in u (0.1).
    Gate 0.05: track 0 keeps GT 0; track 1 lets GT 1 go and detection 0 is matched to it.
    No gate (MapTracker): both tracks follow their GT and the detection is unmatched."""
    targets = _targets(config)
    gt = targets.points
    points = torch.stack([gt[1], gt[0] + torch.tensor([0.0, 0.02]), gt[1] + torch.tensor([0.1, 0.0])])
    decoder = DecoderOutput(points=points[None], logits=torch.zeros(1, 3, 3), queries=torch.zeros(3, 4))
    ids = np.array([7, 9])

    def pairs(gate: float) -> set[tuple[int, int]]:
        match = frame_loss(decoder, None, 1, ids, targets, LossConfig(track_gate=gate)).assignment
        return set(zip(match.query_index.tolist(), match.gt_index.tolist()))

    assert pairs(0.05) == {(0, 1), (1, 0)}
    assert pairs(0.0) == {(1, 0), (2, 1)}
