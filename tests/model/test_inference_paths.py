"""The network's restructured hot paths against straightforward reference implementations of what they
compute, on random inputs and non-trivial weights (issue 23: same weights, same outputs).

- `PointReadout.projected_patches` (a convolution sampled once per point) against `patch_proj` of the
  point's 3x3 bilinear patches (`patches`), points inside and outside the ROI;
- `SpatialCrossAttention` (rebatched per camera, weights in grid_sample's layout) against a dense
  per-camera loop over every query with the visibility mask;
- the ResNet's channels-last stem against the same modules in the default layout;
- `BevEncoder.camera_slots`: reused while the cameras are the same, recomputed when they change.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from histrackmap.model.backbone import ResNet
from histrackmap.model.bev_encoder import BevEncoder, CameraSlots, SpatialCrossAttention
from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import PointReadout
from histrackmap.model.geometry import project_points


def test_point_readout_projection_equals_the_projection_of_its_patches() -> None:
    torch.manual_seed(0)
    readout = PointReadout(channels=16, bev_channels=5, num_points=7, window=3)
    torch.nn.init.normal_(readout.patch_proj.bias)
    bev = torch.randn(5, 9, 13)
    reference = torch.rand(11, 7, 2) * 1.4 - 0.2  # some points outside the ROI, some beyond the padding
    with torch.no_grad():
        expected = readout.patch_proj(readout.patches(reference, bev).reshape(11, 7, -1))
        got = readout.projected_patches(reference, bev)
    assert got.shape == (11, 7, 16)
    assert (got - expected).abs().max() < 1e-5 * max(1.0, float(expected.abs().max()))


def test_point_readout_projection_with_a_five_cell_window() -> None:
    torch.manual_seed(1)
    readout = PointReadout(channels=8, bev_channels=3, num_points=4, window=5)
    bev = torch.randn(3, 6, 10)
    reference = torch.rand(5, 4, 2) * 1.2 - 0.1
    expected = readout.patch_proj(readout.patches(reference, bev).reshape(5, 4, -1))
    assert torch.allclose(readout.projected_patches(reference, bev), expected, atol=1e-5)


def reference_cross_attention(module: SpatialCrossAttention, query: torch.Tensor, samples: torch.Tensor,
                              visible: torch.Tensor, features: list[torch.Tensor]) -> torch.Tensor:
    """Every camera samples every query (no rebatching); a camera that sees no height of a query's
    pillar is masked out; the cameras that see it are averaged."""
    num_queries, channels = query.shape
    heads, levels, points = module.heads, module.levels, module.points
    head_channels = channels // heads
    offsets = module.sampling_offsets(query).view(num_queries, heads, levels, points, 2)
    weights = module.attention_weights(query).view(num_queries, heads, levels * points).softmax(-1)
    weights = weights.view(num_queries, heads, levels, points)
    seen = visible.any(-1)  # (N_cam, Q)
    summed = query.new_zeros(num_queries, channels)
    for camera in range(samples.shape[0]):
        start = samples[camera][:, module.height_of_point]  # (Q, P, 2)
        contribution = query.new_zeros(num_queries, heads, head_channels)
        for level, feature in enumerate(features):
            height, width = feature.shape[-2:]
            value = module.value_proj(feature[camera:camera + 1])[0].view(heads, head_channels, height, width)
            for head in range(heads):
                step = offsets[:, head, level] * query.new_tensor([2.0 / width, 2.0 / height])
                grid = (start + step)[None]  # (1, Q, P, 2)
                sampled = F.grid_sample(value[head][None], grid, mode="bilinear", padding_mode="zeros",
                                        align_corners=False)[0]  # (C/h, Q, P)
                contribution[:, head] += (sampled * weights[:, head, level][None]).sum(-1).T
        summed += contribution.reshape(num_queries, channels) * seen[camera][:, None]
    return module.output_proj(summed / seen.sum(0).clamp(min=1)[:, None])


def test_spatial_cross_attention_equals_a_dense_per_camera_loop(make_cameras) -> None:
    torch.manual_seed(0)
    module = SpatialCrossAttention(channels=8, value_channels=6, heads=2, levels=2, points=4, heights=2)
    torch.nn.init.normal_(module.sampling_offsets.weight, std=0.5)  # offsets that differ per query
    torch.nn.init.normal_(module.attention_weights.weight)  # attention that is not uniform
    cameras = make_cameras(3)
    hw = (32, 64)
    xs, ys = torch.meshgrid(torch.linspace(-20, 20, 9), torch.linspace(-10, 10, 5), indexing="xy")
    pillars = torch.stack([xs, ys], -1).reshape(-1, 1, 2).expand(-1, 2, 2)
    pillars = torch.cat([pillars, torch.tensor([-0.5, 0.5]).view(1, 2, 1).expand(len(pillars), 2, 1)], -1)
    samples, visible = project_points(pillars, cameras, hw)
    assert 0 < int(visible.any(-1).sum()) < visible.shape[0] * visible.shape[1]  # some cells unseen by some camera
    features = [torch.randn(3, 6, 4, 8), torch.randn(3, 6, 2, 4)]
    query = torch.randn(len(pillars), 8)
    expected = reference_cross_attention(module, query, samples, visible, features)
    got = module(query, CameraSlots.of(samples, visible), features)
    assert (got - expected).abs().max() < 1e-5


def test_channels_last_stem_gives_the_default_layouts_features(config: ModelConfig) -> None:
    torch.manual_seed(0)
    resnet = ResNet(config).eval()
    for module in resnet.modules():  # the zero init of the last norms would hide the stages
        if isinstance(module, torch.nn.GroupNorm):
            torch.nn.init.normal_(module.weight)
    images = torch.randn(2, 3, config.image_height, config.image_width)
    with torch.no_grad():
        x = resnet.stem(images)
        expected = []
        for index, stage in enumerate(resnet.stages):
            x = stage(x)
            if index >= 1:
                expected.append(x)
        got = resnet(images)
    assert all(g.is_contiguous() for g in got)
    assert max(float((g - e).abs().max()) for g, e in zip(got, expected)) < 1e-4


def test_camera_slots_are_reused_for_the_same_cameras_only(config: ModelConfig, make_cameras) -> None:
    encoder = BevEncoder(config).eval()
    hw = (config.image_height, config.image_width)
    first, turned = make_cameras(2), make_cameras(3)[:2]
    with torch.no_grad():
        a = encoder.camera_slots(first, hw)
        assert encoder.camera_slots(first.clone(), hw) is a  # same bytes: the same slots
        b = encoder.camera_slots(turned, hw)
    fresh = CameraSlots.of(*project_points(encoder.pillars, turned, hw))
    assert b is not a and torch.equal(b.order, fresh.order) and torch.equal(b.samples, fresh.samples)
    with torch.inference_mode():
        encoder.camera_slots(turned, hw)
    # with autograd the slots are computed afresh (no inference tensors in a training graph)
    pv = [torch.randn(2, config.fpn_channels, h, w, requires_grad=True) for h, w in ((4, 8), (2, 4), (1, 2))]
    encoder.train()
    encoder(pv, turned, hw).sum().backward()
    assert pv[0].grad is not None
