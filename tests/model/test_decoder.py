"""MapDecoder: shapes of every layer's output, points in [0, 1], track queries decoded with the rest."""

from __future__ import annotations

import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import MapDecoder, PointDeformableAttention


def test_outputs_per_layer_and_normalised_points(config: ModelConfig) -> None:
    torch.manual_seed(0)
    decoder = MapDecoder(config)
    bev = torch.randn(config.bev_channels, 10, 20) * 3.0
    tracks = torch.randn(3, config.decoder_channels)
    references = torch.tensor([[-0.5, 0.2], [0.5, 0.5], [1.2, 0.9]]).repeat(3, config.num_points // 3 + 1, 1)[
        :, :config.num_points]  # partly outside the ROI
    # make the point heads move the points a lot
    for head in decoder.point_heads:
        torch.nn.init.normal_(head[-1].weight, std=5.0)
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
