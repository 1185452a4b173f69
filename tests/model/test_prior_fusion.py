"""Prior fusion: even sample selection, padding masks, class embedding, what each prior reads."""

from __future__ import annotations

import dataclasses

import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.prior_fusion import PriorFusion, select_evenly


def test_select_evenly_by_hand() -> None:
    mask = torch.tensor([[1, 0, 1, 1, 0, 1, 1, 1], [0, 0, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 1, 0]], dtype=torch.bool)
    index, keep = select_evenly(mask, 3)
    # row 0: 6 valid columns (0, 2, 3, 5, 6, 7), 3 kept at ranks 0, 2, 4 -> columns 0, 3, 6
    assert index[0].tolist() == [0, 3, 6] and keep[0].tolist() == [True, True, True]
    assert keep[1].tolist() == [False, False, False]
    assert index[2, :2].tolist() == [1, 6] and keep[2].tolist() == [True, True, False]


def _inputs(config: ModelConfig, make_cameras):
    torch.manual_seed(1)
    valid = torch.zeros(2, 10, 20, dtype=torch.bool)
    valid[0, 4:6, 12:18] = True  # track 0: a patch ahead of the ego (x in 6..24 m, y in -3..3 m)
    bev = torch.randn(config.bev_channels, 10, 20)
    pv = torch.randn(2, config.fpn_channels, 4, 8)
    return torch.randn(2, config.decoder_channels), torch.tensor([1, 2]), valid, bev, pv, make_cameras(2)


def test_bev_prior_reads_only_the_valid_pixels(config: ModelConfig, make_cameras) -> None:
    config = dataclasses.replace(config, use_pv_prior=False)
    fusion = PriorFusion(config).eval()
    queries, classes, valid, bev, pv, cameras = _inputs(config, make_cameras)
    hw = (config.image_height, config.image_width)
    with torch.no_grad():
        base = fusion(queries, classes, valid, bev, pv, cameras, hw)
        elsewhere = bev.clone()
        elsewhere[:, :, :10] += 5.0  # cells behind the ego: nobody's valid pixels
        inside = bev.clone()
        inside[:, 4, 12] += 5.0
        moved_elsewhere = fusion(queries, classes, valid, elsewhere, pv, cameras, hw)
        moved_inside = fusion(queries, classes, valid, inside, pv, cameras, hw)
    assert torch.allclose(base, moved_elsewhere)
    assert not torch.allclose(base[0], moved_inside[0])
    assert torch.allclose(base[1], moved_inside[1])  # track 1 has no valid pixel: "no prior" key only


def test_pv_prior_reads_the_cameras_that_see_the_pixels(config: ModelConfig, make_cameras) -> None:
    config = dataclasses.replace(config, use_bev_prior=False)
    fusion = PriorFusion(config).eval()
    queries, classes, valid, bev, pv, cameras = _inputs(config, make_cameras)
    hw = (config.image_height, config.image_width)
    with torch.no_grad():
        base = fusion(queries, classes, valid, bev, pv, cameras, hw)
        back = pv.clone()
        back[1] += 5.0  # camera 1 looks backwards: track 0's pixels are ahead
        front = pv.clone()
        front[0] += 5.0
        assert torch.allclose(base, fusion(queries, classes, valid, bev, back, cameras, hw))
        changed = fusion(queries, classes, valid, bev, front, cameras, hw)
    assert not torch.allclose(base[0], changed[0]) and torch.allclose(base[1], changed[1])


def test_class_embedding_only(config: ModelConfig, make_cameras) -> None:
    config = dataclasses.replace(config, use_pv_prior=False, use_bev_prior=False)
    fusion = PriorFusion(config)
    queries, classes, valid, bev, pv, cameras = _inputs(config, make_cameras)
    out = fusion(queries, classes, valid, bev, pv, cameras, (config.image_height, config.image_width))
    assert torch.allclose(out, queries + fusion.class_embedding.weight[classes])
    empty = fusion(queries[:0], classes[:0], valid[:0], bev, pv, cameras, (config.image_height, config.image_width))
    assert empty.shape == (0, config.decoder_channels)
