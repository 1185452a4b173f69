"""What one training stage does: `TrainConfig`, the stage's frozen parts, parameter groups, learning rate.

MapTracker's three stages (its `plugin/configs/maptracker/*_stage{1,2,3}_*.py`), which HisTrackMap
keeps (docs/model.md):

| stage | trains | loss | cosine floor (`min_lr_ratio`) | clips per GPU |
|---|---|---|---|---|
| 1 BEV pre-training | backbone, BEV encoder, seg head | BEV segmentation | 5e-2 | 1 |
| 2 decoder warm-up | decoder, prior fusion (BEV parts frozen) | vectors | 0.95 | 6 |
| 3 joint fine-tuning | everything | vectors + segmentation | 3e-3 | 2 |

AdamW (lr 5e-4, weight decay 1e-2), gradient norm clipped at 35, linear warm-up from 1/3 over 500
iterations then cosine annealing over the whole run (mmcv's `CosineAnnealing` with `warmup='linear'`).
Learning-rate multipliers: the image backbone x `backbone_lr_mult` (MapTracker: 0.1 for its
ImageNet-pretrained ResNet; 1.0 here by default, since ours trains from scratch unless
`--backbone-weights` is given); in stage 3 the FPN neck, the BEV encoder (MapTracker's "transformer"
and "positional_encoding") and the seg head x 0.5.
Backbone gradients: on the clip's last frame only (stage 1: first and last), as MapTracker's
`backprop_backbone_ids`. Training-time pose noise on the track propagation: 0.08 rad yaw and
0.25 m per axis (MapTracker's `add_noise_to_pose`). Track queries are detached between frames.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch

from histrackmap.training.losses import LossConfig
from histrackmap.model.model import HisTrackMap
from histrackmap.training.track_queries import TRAIN_TRACK_SCORE

STAGE_MIN_LR_RATIO = {1: 5e-2, 2: 0.95, 3: 3e-3}
STAGE_CLIPS_PER_STEP = {1: 1, 2: 6, 3: 2}
BACKBONE_GRAD_FRAMES = ("last", "first_last", "all")
BOOKKEEPING_FIELDS = ("log_every", "save_every", "val_every")
PRECISIONS = ("fp32", "bf16")
VALIDATION_METRICS = ("mAP", "CmAP", "GmAP")  # the validation results `keep_best` can rank by


@dataclass(frozen=True)
class TrainConfig:
    """One stage's optimisation, frozen. `TrainConfig.for_stage(s)` gives MapTracker's values."""

    stage: int = 3
    steps: int = 1000  # optimiser steps
    clips_per_step: int = 2  # gradients of this many clips are averaged per step (the batch)
    lr: float = 5e-4
    backbone_lr_mult: float = 1.0  # 0.1 for an ImageNet-pretrained backbone (MapTracker)
    stage3_bev_lr_mult: float = 0.5  # stage 3: neck, BEV encoder and seg head (MapTracker)
    weight_decay: float = 1e-2
    grad_clip: float = 35.0
    warmup_steps: int = 500  # at most a tenth of the run
    warmup_ratio: float = 1.0 / 3.0
    min_lr_ratio: float = 3e-3
    clip_frames: int = 5
    clip_span: int = 10
    backbone_grad_frames: str = "last"  # "last", "first_last" (stage 1) or "all"
    pose_noise_t_m: float = 0.25
    pose_noise_r_rad: float = 0.08
    track_score: float = TRAIN_TRACK_SCORE
    detach_tracks: bool = True
    cache_bev: bool = False  # stage 2: the frozen encoder's output computed once per frame (`training.features`)
    prior_fusion: bool = True  # False: the paper's ablation baseline (no class embedding, no PV / BEV prior)
    precision: str = "fp32"  # "bf16": each frame's forward under autocast (MapTracker trained in fp32)
    seed: int = 0
    log_every: int = 10
    save_every: int = 200
    val_every: int = 0  # 0: no periodic validation
    keep_best: bool = False  # end the stage with the weights of its best validation (not its last step's)
    keep_best_metrics: tuple[str, ...] = ("mAP",)  # `keep_best`'s score: the mean of these validation metrics
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        if self.stage not in (1, 2, 3):
            raise ValueError(f"TrainConfig.stage must be 1, 2 or 3, got {self.stage}")
        if self.steps < 1 or self.clips_per_step < 1 or self.clip_frames < 1 or self.clip_span < self.clip_frames:
            raise ValueError("TrainConfig needs steps >= 1, clips_per_step >= 1 and clip_span >= clip_frames >= 1")
        if self.backbone_grad_frames not in BACKBONE_GRAD_FRAMES:
            raise ValueError(f"TrainConfig.backbone_grad_frames must be one of {BACKBONE_GRAD_FRAMES}, "
                             f"got {self.backbone_grad_frames!r}")
        if self.lr <= 0 or not 0 <= self.min_lr_ratio <= 1 or not 0 < self.warmup_ratio <= 1:
            raise ValueError("TrainConfig needs lr > 0, min_lr_ratio in [0, 1] and warmup_ratio in (0, 1]")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.cache_bev and self.stage != 2:
            raise ValueError("TrainConfig.cache_bev needs stage 2 (the only stage that freezes the encoder)")
        if self.pose_noise_t_m < 0 or self.pose_noise_r_rad < 0 or self.val_every < 0:
            raise ValueError("TrainConfig: pose noise and val_every must be >= 0")
        if not self.keep_best_metrics or any(m not in VALIDATION_METRICS for m in self.keep_best_metrics):
            raise ValueError(f"TrainConfig.keep_best_metrics must be some of {VALIDATION_METRICS}, "
                             f"got {self.keep_best_metrics!r}")

    @classmethod
    def for_stage(cls, stage: int, **overrides: Any) -> "TrainConfig":
        """MapTracker's schedule of `stage` (cosine floor, clips per step, backbone gradient frames)."""
        values: dict[str, Any] = {"stage": stage, "min_lr_ratio": STAGE_MIN_LR_RATIO.get(stage, 3e-3),
                                  "clips_per_step": STAGE_CLIPS_PER_STEP.get(stage, 1),
                                  "backbone_grad_frames": "first_last" if stage == 1 else "last"}
        values.update(overrides)
        return cls(**values)

    def backbone_grad(self, position: int, count: int) -> bool:
        """Whether frame `position` of a clip of `count` frames back-propagates into the backbone."""
        last = position == count - 1
        if self.backbone_grad_frames == "all":
            return True
        if self.backbone_grad_frames == "first_last":
            return last or position == 0
        return last

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def identity(self) -> dict[str, Any]:
        """What the trained weights depend on: every field but the logging / saving periods."""
        return {k: v for k, v in self.to_json().items() if k not in BOOKKEEPING_FIELDS}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "TrainConfig":
        values = dict(data)
        values["loss"] = LossConfig(**values.get("loss", {}))
        if "keep_best_metrics" in values:  # JSON has lists, the config tuples
            values["keep_best_metrics"] = tuple(values["keep_best_metrics"])
        return cls(**values)


def apply_stage(model: HisTrackMap, stage: int, loss: LossConfig, *, prior_fusion: bool = True) -> LossConfig:
    """Freeze / switch what the stage trains; returns the stage's loss config. `prior_fusion` False
    switches the Map-Trajectory Prior Fusion off entirely (the paper's Table 4 baseline)."""
    for parameter in model.parameters():
        parameter.requires_grad_(True)
    frozen: list[torch.nn.Module] = []
    if stage == 1:
        frozen = [model.decoder, model.prior_fusion]
        loss = dataclasses.replace(loss, use_vector_loss=False, use_seg_loss=True)
    elif stage == 2:
        frozen = [model.backbone, model.bev_encoder, model.seg_head]
        model.set_prior_fusion(use_class_embedding=True, use_pv_prior=True, use_bev_prior=True)
        loss = dataclasses.replace(loss, use_vector_loss=True, use_seg_loss=False)
    else:
        model.set_prior_fusion(use_class_embedding=True, use_pv_prior=False, use_bev_prior=True)
        loss = dataclasses.replace(loss, use_vector_loss=True, use_seg_loss=True)
    if not prior_fusion:
        model.set_prior_fusion(use_class_embedding=False, use_pv_prior=False, use_bev_prior=False)
    for module in frozen:
        for parameter in module.parameters():
            parameter.requires_grad_(False)
    return loss


def parameter_groups(model: HisTrackMap, config: TrainConfig) -> list[dict[str, Any]]:
    """AdamW groups with their `lr_mult` (every parameter registered, frozen or not, so that the
    optimizer state of a stage can be resumed whatever it freezes)."""
    bev_mult = config.stage3_bev_lr_mult if config.stage == 3 else 1.0
    named = [("backbone", list(model.backbone.resnet.parameters()), config.backbone_lr_mult),
             ("bev", [*model.backbone.fpn.parameters(), *model.bev_encoder.parameters(),
                      *model.seg_head.parameters()], bev_mult)]
    seen = {id(p) for _, params, _ in named for p in params}
    named.append(("heads", [p for p in model.parameters() if id(p) not in seen], 1.0))
    return [{"name": name, "params": params, "lr": config.lr * mult, "lr_mult": mult} for name, params, mult in named]


def build_optimizer(model: HisTrackMap, config: TrainConfig) -> torch.optim.AdamW:
    return torch.optim.AdamW(parameter_groups(model, config), lr=config.lr, weight_decay=config.weight_decay)


def lr_factor(step: int, config: TrainConfig) -> float:
    """mmcv's CosineAnnealing with linear warm-up: cosine from 1 to `min_lr_ratio` over the whole
    run, times `1 - (1 - warmup_ratio) (1 - step / warmup)` during the warm-up (at most a tenth of
    the run)."""
    progress = min(step / max(1, config.steps), 1.0)
    factor = config.min_lr_ratio + (1.0 - config.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    warmup = min(config.warmup_steps, config.steps // 10)
    if warmup and step < warmup:
        factor *= 1.0 - (1.0 - config.warmup_ratio) * (1.0 - step / warmup)
    return factor


def set_learning_rate(optimizer: torch.optim.Optimizer, step: int, config: TrainConfig) -> float:
    factor = lr_factor(step, config)
    for group in optimizer.param_groups:
        group["lr"] = config.lr * group["lr_mult"] * factor
    return config.lr * factor


__all__ = ["BACKBONE_GRAD_FRAMES", "PRECISIONS", "STAGE_CLIPS_PER_STEP", "STAGE_MIN_LR_RATIO", "TrainConfig", "apply_stage",
           "build_optimizer", "lr_factor", "parameter_groups", "set_learning_rate"]
