"""Encoder outputs computed once per frame: the stage-2 cache gives the uncached losses, the oracle BEV
is the GT raster."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F

from histrackmap.training.features import encode_frames, oracle_features
from histrackmap.training.losses import LossConfig
from histrackmap.model.model import HisTrackMap
from histrackmap.training.schedule import TrainConfig, apply_stage
from histrackmap.training.training import clip_backward


def _stage2_loss(model: HisTrackMap, clip, config: TrainConfig) -> tuple[dict[str, float], list[torch.Tensor]]:
    loss_config = apply_stage(model, 2, LossConfig())
    model.zero_grad(set_to_none=True)
    parts = clip_backward(model, clip, loss_config, config, np.random.default_rng(3))
    grads = [p.grad.clone() for p in model.decoder.parameters() if p.grad is not None]
    return parts, grads


def test_cached_bev_reproduces_the_uncached_stage_2_loss(frame_cache, config) -> None:  # noqa: ANN001
    torch.manual_seed(0)
    model = HisTrackMap(config)
    train_config = TrainConfig.for_stage(2, steps=1, track_score=0.0)  # every matched query becomes a track
    clip = frame_cache.clip(0, [0, 1, 2, 3])  # consecutive from the scene's start: the cache's memory is the clip's
    uncached, uncached_grads = _stage2_loss(model, clip, train_config)
    cached_cache = frame_cache.with_features(encode_frames(model, frame_cache))
    cached, cached_grads = _stage2_loss(model, cached_cache.clip(0, [0, 1, 2, 3]), train_config)
    assert uncached["tracks"] > 0  # the clip propagated tracks, so prior fusion and track queries took part
    for key in ("class", "points", "total", "tracks"):
        assert cached[key] == uncached[key] or abs(cached[key] - uncached[key]) < 1e-5 * abs(uncached[key])
    assert len(cached_grads) == len(uncached_grads)
    for a, b in zip(cached_grads, uncached_grads):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)
    # a clip that skips frames fuses the scene's previous frame as memory, not the clip's: not the same
    skipped, _ = _stage2_loss(model, frame_cache.clip(0, [0, 2, 4]), train_config)
    cached_skipped, _ = _stage2_loss(model, cached_cache.clip(0, [0, 2, 4]), train_config)
    assert skipped["total"] != cached_skipped["total"]


def test_inputs_with_features_skip_the_encoder(frame_cache, config) -> None:  # noqa: ANN001
    from histrackmap.model.inputs import inputs_from_images
    from histrackmap.model.model import TrackState

    model = HisTrackMap(config)
    frame = frame_cache.frame(0, 0)
    features = oracle_features(model, frame)
    inputs = inputs_from_images(frame.images, np.eye(4), features=features)
    pv, bev = model.encode(inputs, TrackState.empty(config))
    assert bev is features.bev and pv[0] is features.pv0


def test_the_oracle_bev_is_the_gt_raster_on_the_bev_grid(frame_cache, config) -> None:  # noqa: ANN001
    model = HisTrackMap(config)
    frame = frame_cache.frame(0, 2)
    features = oracle_features(model, frame)
    height, width = config.bev_shape
    assert features.bev.shape == (config.bev_channels, height, width)
    seg = frame.targets.seg  # (3, 2H, 2W): a BEV cell is covered when any of its 2x2 seg cells is
    assert torch.equal(features.bev[:3], F.max_pool2d(seg[None], 2)[0])
    assert features.bev[3:].abs().sum() == 0 and features.bev[:3].sum() > 0
    cameras = frame.images.rgb.shape[0]
    assert features.pv0.shape == (cameras, config.fpn_channels, config.image_height // 8, config.image_width // 8)


def test_cache_bev_is_a_stage_2_option_only() -> None:
    import pytest

    assert TrainConfig.for_stage(2, cache_bev=True).cache_bev
    with pytest.raises(ValueError, match="stage 2"):
        TrainConfig.for_stage(3, cache_bev=True)
    assert dataclasses.replace(TrainConfig.for_stage(2), cache_bev=False).cache_bev is False
