"""Queries seeded from a dense BEV head: peak selection, directions and segments by hand."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import MapDecoder
from histrackmap.training.losses import LossConfig, dense_loss
from histrackmap.model.seeding import Seeds, greedy_peaks, principal_directions, seed_segments
from histrackmap.types import Roi


def _row(values: list[float]) -> torch.Tensor:
    return torch.tensor(values)[None, None, :]  # (1 class, 1 row, W)


def test_a_plateau_is_seeded_every_radius_plus_one_cells() -> None:
    # a thin line's probabilities are equal: cell 0 first (the first maximum), it suppresses 0..1,
    # then cell 2 (suppresses 1..3), then cell 4
    seeds = greedy_peaks(_row([0.9] * 8), k=3, radius=1)
    assert seeds.cells[:, 1].tolist() == [0, 2, 4]
    assert seeds.cells[:, 0].tolist() == [0, 0, 0]
    assert seeds.class_ids.tolist() == [0, 0, 0]


def test_peaks_by_probability_with_suppression() -> None:
    # 0.9 at column 1 suppresses columns 0..2 (0.8 among them); the best cell left is column 4 (0.7)
    seeds = greedy_peaks(_row([0.1, 0.9, 0.8, 0.2, 0.7]), k=2, radius=1)
    assert seeds.cells[:, 1].tolist() == [1, 4]
    assert torch.allclose(seeds.scores, torch.tensor([0.9, 0.7]))


def test_too_few_peaks_fill_with_the_best_suppressed_cells() -> None:
    # column 1 suppresses all three; the second seed is the most probable suppressed cell, column 2
    seeds = greedy_peaks(_row([0.1, 0.9, 0.8]), k=2, radius=1)
    assert seeds.cells[:, 1].tolist() == [1, 2]


def test_peaks_are_per_class_and_suppress_in_two_dimensions() -> None:
    probability = torch.zeros(2, 3, 3)
    probability[0, 0, 0] = 0.9
    probability[0, 1, 1] = 0.8  # within one cell of (0, 0) diagonally: suppressed
    probability[0, 2, 2] = 0.7
    probability[1, 1, 1] = 0.6  # another class: not suppressed by class 0's seeds
    seeds = greedy_peaks(probability, k=2, radius=1)
    assert seeds.class_ids.tolist() == [0, 0, 1, 1]
    assert seeds.cells[:2].tolist() == [[0, 0], [2, 2]]
    assert seeds.cells[2].tolist() == [1, 1]


def test_bad_peak_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="greedy_peaks"):
        greedy_peaks(_row([0.5, 0.5]), k=3, radius=1)


def _seeds(cells: list[list[int]]) -> Seeds:
    count = len(cells)
    return Seeds(class_ids=torch.zeros(count, dtype=torch.long), cells=torch.tensor(cells), scores=torch.ones(count))


@pytest.mark.parametrize(("line", "expected"), [("row", (1.0, 0.0)), ("column", (0.0, 1.0)),
                                                 ("diagonal", (math.sqrt(0.5), math.sqrt(0.5)))])
def test_principal_direction_of_a_line(line: str, expected: tuple[float, float]) -> None:
    probability = torch.zeros(1, 7, 7)
    index = torch.arange(7)
    if line == "row":
        probability[0, 3, :] = 1.0
    elif line == "column":
        probability[0, :, 3] = 1.0
    else:
        probability[0, index, index] = 1.0
    direction = principal_directions(probability, _seeds([[3, 3]]), radius=2)[0]
    assert torch.allclose(direction, torch.tensor(expected), atol=1e-6)


def test_seed_segment_in_roi_coordinates() -> None:
    # cell (row 12, column 25) of 1.2 m cells over 60 x 30 m: centre x = 25.5 * 1.2 - 30 = 0.6 m,
    # y = 12.5 * 1.2 - 15 = 0 m; 6 m along x in 3 points: x = -2.4, 0.6, 3.6 -> u = 0.46, 0.51, 0.56
    segment = seed_segments(_seeds([[12, 25]]), torch.tensor([[1.0, 0.0]]), 3, 6.0, 1.2, Roi(60.0, 30.0))
    assert torch.allclose(segment[0], torch.tensor([[0.46, 0.5], [0.51, 0.5], [0.56, 0.5]]), atol=1e-6)


def test_dense_loss_by_hand() -> None:
    # logits 0 on a (3, 1, 2) grid; the (3, 2, 4) raster has one class-0 cell in the left 2 x 2 block,
    # so the pooled target is class 0 = [1, 0], the others 0. Focal at p = 0.5: 0.25 * 0.25 ln 2 for the
    # positive, 0.75 * 0.25 ln 2 for each of the 5 negatives -> mean ln 2 / 6; dice: class 0
    # 1 - (2 * 0.5 + 1) / (1 + 1 + 1) = 1/3, classes 1, 2: 1 - 1 / (1 + 0 + 1) = 1/2 -> mean 4/9
    seg = torch.zeros(3, 2, 4)
    seg[0, 1, 0] = 1.0
    loss = dense_loss(torch.zeros(3, 1, 2), seg, LossConfig())
    assert abs(loss.item() - (10.0 * math.log(2.0) / 6.0 + 4.0 / 9.0)) < 1e-6


def test_seeded_queries_start_on_the_dense_heads_lines() -> None:
    config = dataclasses.replace(ModelConfig.tiny(), seed_per_class=2, seed_radius=2)
    decoder = MapDecoder(config).eval()
    seeder = decoder.seeder
    assert seeder is not None
    with torch.no_grad():  # a head whose class-c logits are BEV channel c (minus 0.5): the oracle's raster
        seeder.head.hidden.weight.zero_()
        seeder.head.hidden.bias.zero_()
        seeder.head.out.weight.zero_()
        for c in range(3):
            seeder.head.hidden.weight[c, c, 1, 1] = 1.0
            seeder.head.out.weight[c, c, 0, 0] = 1.0
        seeder.head.bias.fill_(-0.5)
    height, width = config.bev_shape
    bev = torch.zeros(config.bev_channels, height, width)
    bev[1, 12, 10:30] = 1.0  # a divider along x through row 12
    with torch.no_grad():
        out = decoder(bev, torch.zeros(0, config.decoder_channels), torch.zeros(0, config.num_points, 2))
    # the point heads start at zero offsets: layer 0's points are the initial references
    divider = out.points[0, 2:4]  # class 1's two seeds: columns 10 and 13 of row 12, along x
    assert out.dense_logits is not None and out.dense_logits.shape == (3, height, width)
    assert torch.allclose(divider[..., 1], torch.full_like(divider[..., 1], 12.5 / height), atol=1e-6)
    centres = divider.mean(dim=1)[:, 0] * config.roi_x_m - config.roi.half_x_m
    assert np.allclose(centres.numpy(), [(10.5) * config.bev_cell_m - 30.0, 13.5 * config.bev_cell_m - 30.0], atol=1e-5)
    extent = (divider[:, -1, 0] - divider[:, 0, 0]).abs() * config.roi_x_m
    assert np.allclose(extent.numpy(), config.seed_length_m, atol=1e-5)


def test_seed_config_is_validated() -> None:
    with pytest.raises(ValueError, match="seed_per_class"):
        dataclasses.replace(ModelConfig.tiny(), seed_per_class=34)  # 3 x 34 > 100 queries
    with pytest.raises(ValueError, match="seed_length_m"):
        dataclasses.replace(ModelConfig.tiny(), seed_per_class=2, seed_length_m=0.0)
