"""MapDecoder: shapes of every layer's output, points in [0, 1], track queries decoded with the rest."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import MapDecoder, PointDeformableAttention


@pytest.mark.parametrize("window", [0, 3])  # the paper's query head, the tiny preset's per-point readout
def test_outputs_per_layer_and_normalised_points(config: ModelConfig, window: int) -> None:
    torch.manual_seed(0)
    config = dataclasses.replace(config, decoder_point_window=window)
    decoder = MapDecoder(config)
    bev = torch.randn(config.bev_channels, 10, 20) * 3.0
    tracks = torch.randn(3, config.decoder_channels)
    references = torch.tensor([[-0.5, 0.2], [0.5, 0.5], [1.2, 0.9]]).repeat(3, config.num_points // 3 + 1, 1)[
        :, :config.num_points]  # partly outside the ROI
    # make the point heads move the points a lot
    for head in decoder.point_heads:
        torch.nn.init.normal_((head.head if window else head)[-1].weight, std=5.0)
    out = decoder(bev, tracks, references)
    count = config.num_queries + 3
    assert out.points.shape == (config.decoder_layers, count, config.num_points, 2)
    assert out.logits.shape == (config.decoder_layers, count, 3)
    assert out.queries.shape == (count, config.decoder_channels)
    assert out.points.min() >= 0.0 and out.points.max() <= 1.0
    assert torch.allclose(out.scores, out.logits[-1].sigmoid().max(-1).values)
    assert 0.0 < float(out.points.detach().std())


def test_deformable_attention_reads_the_bev_at_the_reference_points() -> None:
    # Zero offsets and uniform weights: the output is the mean of the value at the points.
    attention = PointDeformableAttention(channels=2, value_channels=1, heads=1, num_points=2, per_ref=1)
    with torch.no_grad():
        attention.sampling_offsets.bias.zero_()
        attention.value_proj.weight.copy_(torch.tensor([[1.0], [0.0]]))
        attention.value_proj.bias.zero_()
        attention.output_proj.weight.copy_(torch.eye(2))
        attention.output_proj.bias.zero_()
    bev = torch.zeros(1, 10, 20)
    bev[0, 2, 5] = 4.0  # cell centre at u = 5.5 / 20, v = 2.5 / 10
    reference = torch.tensor([[[5.5 / 20, 2.5 / 10], [0.9, 0.9]]])
    out = attention(torch.zeros(1, 2), reference, bev)
    assert torch.allclose(out, torch.tensor([[2.0, 0.0]]))


def test_deformable_attention_starts_with_each_head_looking_another_way() -> None:
    """Initial offsets (BEV cells): head h at angle 2 pi h / 4 on the unit square, the k-th sample of a
    point k + 1 cells out, the same for every reference point."""
    attention = PointDeformableAttention(channels=8, value_channels=4, heads=4, num_points=3, per_ref=2)
    offsets = attention.sampling_offsets.bias.detach().view(4, 3, 2, 2)
    expected = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    assert torch.allclose(offsets[:, 0, 0], expected, atol=1e-6)
    assert torch.allclose(offsets[:, 2, 1], 2 * expected, atol=1e-6)


def test_point_readout_reads_the_window_around_each_point() -> None:
    from histrackmap.model.decoder import PointReadout

    readout = PointReadout(channels=8, bev_channels=1, num_points=3, window=3)
    rows, cols = torch.meshgrid(torch.arange(4.0), torch.arange(5.0), indexing="ij")
    bev = (10.0 * rows + cols)[None]  # cell (r, c) holds 10 r + c; H = 4, W = 5
    centre = lambda r, c: [(c + 0.5) / 5.0, (r + 0.5) / 4.0]  # noqa: E731 - normalised (x, y) of a cell centre
    reference = torch.tensor([[centre(1, 2), centre(2, 1), centre(0, 0)]])
    patch = readout.patches(reference, bev)[0, :, :, 0]  # (N_p, 9)
    assert patch[0].tolist() == [1, 2, 3, 11, 12, 13, 21, 22, 23]
    assert patch[1].tolist() == [10, 11, 12, 20, 21, 22, 30, 31, 32]
    assert patch[2].tolist() == [0, 0, 0, 0, 0, 1, 0, 10, 11]  # outside the grid reads 0


def test_point_readout_ties_each_offset_to_what_its_own_point_saw() -> None:
    from histrackmap.model.decoder import PointReadout

    torch.manual_seed(0)
    readout = PointReadout(channels=16, bev_channels=4, num_points=2, window=3)
    torch.nn.init.normal_(readout.head[-1].weight)  # the zero init would give zero gradients
    bev = torch.randn(4, 10, 20, requires_grad=True)
    reference = torch.tensor([[[4.5 / 20, 2.5 / 10], [15.5 / 20, 7.5 / 10]]])  # cell centres (2, 4) and (7, 15)
    offsets = readout(torch.randn(1, 16), reference, bev)
    assert offsets.shape == (1, 2, 2)
    (grad,) = torch.autograd.grad(offsets[0, 0].sum(), bev)
    touched = grad.abs().sum(0).nonzero()
    # point 0 sits on the centre of cell (row 2, col 4): its 3x3 window is rows 1-3, cols 3-5 exactly
    assert touched[:, 0].min() >= 1 and touched[:, 0].max() <= 3
    assert touched[:, 1].min() >= 3 and touched[:, 1].max() <= 5
    assert grad[:, 7, 15].abs().sum() == 0  # point 1's cell does not move point 0


def test_the_one_to_many_group_does_not_change_the_one_to_one_predictions(config: ModelConfig) -> None:
    torch.manual_seed(0)
    decoder = MapDecoder(dataclasses.replace(config, aux_queries=12, aux_repeats=3))
    bev = torch.randn(config.bev_channels, 10, 20)
    tracks = torch.randn(2, config.decoder_channels)
    references = torch.rand(2, config.num_points, 2)
    alone = decoder(bev, tracks, references)
    hybrid = decoder(bev, tracks, references, with_aux=True)
    assert alone.aux_points is None and hybrid.aux_points.shape == (config.decoder_layers, 12, config.num_points, 2)
    assert hybrid.aux_logits.shape == (config.decoder_layers, 12, 3)
    assert torch.allclose(alone.points, hybrid.points, atol=1e-6)  # the self-attention mask keeps them apart
    assert torch.allclose(alone.logits, hybrid.logits, atol=1e-6)


def test_a_point_margin_puts_the_roi_edge_inside_the_sigmoids_range() -> None:
    # m = 0.05: [-0.05, 1.05] onto (0, 1), so the edge u = 1 is the sigmoid's 1.05 / 1.1 = 0.954545
    # (gradient p (1 - p) = 0.0434, against 0.0099 at a plain sigmoid's 0.99)
    decoder = MapDecoder(dataclasses.replace(ModelConfig.tiny(), decoder_point_margin=0.05))
    edges = torch.tensor([0.0, 1.0])
    assert torch.allclose(decoder.to_unit(edges), torch.tensor([0.05 / 1.1, 1.05 / 1.1]))
    assert torch.allclose(decoder.from_unit(decoder.to_unit(edges)), edges, atol=1e-7)
    plain = MapDecoder(ModelConfig.tiny())
    assert torch.equal(plain.to_unit(edges), edges) and torch.equal(plain.from_unit(edges), edges)
    with pytest.raises(ValueError, match="decoder_point_margin"):
        dataclasses.replace(ModelConfig.tiny(), decoder_point_margin=0.5)
