"""The training loop with the decoder's issue-25 options: denoising groups and seeded queries train."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.model import HisTrackMap
from histrackmap.training.schedule import TrainConfig, apply_stage
from histrackmap.training.training import clip_backward


def _backward(config: ModelConfig, frame_cache) -> tuple[HisTrackMap, dict[str, float]]:  # noqa: ANN001
    torch.manual_seed(0)
    model = HisTrackMap(config)
    clip = frame_cache.clip(0, [0, 1, 2])
    train_config = TrainConfig.for_stage(2, pose_noise_t_m=0.0, pose_noise_r_rad=0.0)
    loss_config = apply_stage(model, 2, train_config.loss)
    parts = clip_backward(model, clip, loss_config, train_config, np.random.default_rng(0))
    return model, parts


def test_denoising_groups_get_a_loss_and_gradients_in_training_only(config: ModelConfig, frame_cache) -> None:
    model, parts = _backward(dataclasses.replace(config, denoise_groups=2), frame_cache)
    assert parts["denoise"] > 0
    grad = model.decoder.dn_embedding.weight.grad
    assert grad is not None and grad.abs().sum() > 0
    _, plain = _backward(config, frame_cache)
    assert "denoise" not in plain


def test_seeded_queries_train_the_dense_head(config: ModelConfig, frame_cache) -> None:
    model, parts = _backward(dataclasses.replace(config, seed_per_class=2), frame_cache)
    assert parts["dense"] > 0
    seeder = model.decoder.seeder
    assert seeder is not None and seeder.head.out.weight.grad is not None
    assert seeder.head.out.weight.grad.abs().sum() > 0
