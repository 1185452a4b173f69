"""The training loop of HisTrackMap: clips, MapTracker's track queries, steps, checkpoints, validation.

A step averages the gradients of `clips_per_step` clips (the batch). A clip starts with an empty
track state; per frame the network runs, the frame's loss is taken (`losses.frame_loss`) and summed
over the clip (MapTracker), and the next state keeps the queries MapTracker's rule selects
(`track_queries.training_tracks`: matched queries with S >= 0.4 follow their GT instance, unmatched
ones with S >= 0.4 become false-positive tracks trained towards "no object"). The track propagation
(reference points and history maps) is perturbed by the training pose noise; the BEV memory uses
the true motion. Track queries and the BEV memory are detached between frames (MapTracker), so
each frame's graph is back-propagated as soon as its loss is known. Stage 1 (BEV pre-training)
runs the encoder and the seg head only.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from histrackmap.geometry.se3 import planar_pose_noise
from histrackmap.model.checkpoint import CheckpointError, load_training_state, save_checkpoint, training_state_path
from histrackmap.model.data import ClipFrame, SceneFrameCache, sample_clip
from histrackmap.model.inputs import ego_motion_between, inputs_from_images
from histrackmap.model.losses import LossConfig, frame_loss, seg_loss
from histrackmap.model.model import FrameInputs, HisTrackMap, TrackState
from histrackmap.model.schedule import TrainConfig, apply_stage, build_optimizer, set_learning_rate
from histrackmap.model.targets import FrameTargets
from histrackmap.model.track_queries import training_tracks

log = logging.getLogger(__name__)

Validation = Callable[[HisTrackMap], dict[str, Any]]


def clip_backward(model: HisTrackMap, clip: Sequence[ClipFrame], loss_config: LossConfig, config: TrainConfig,
                  rng: np.random.Generator, *, scale: float = 1.0, device: torch.device | None = None) -> dict[str, float]:
    """Run one clip and back-propagate `scale` x its loss (summed over its frames).

    Returns the loss parts summed over the frames (before `scale`), and for stages 2 and 3 `tracks` /
    `fp_tracks`: how many track queries (of them false-positive ones) the frames propagated.
    """
    state = TrackState.empty(model.config, device=device)
    parts: dict[str, float] = {}
    pending: list[torch.Tensor] = []
    previous = None
    for position, frame in enumerate(clip):
        noise = planar_pose_noise(rng, config.pose_noise_t_m, config.pose_noise_r_rad) if position else None
        inputs = inputs_from_images(frame.images, ego_motion_between(frame.local2global, previous), device=device,
                                    history_noise=noise, track_noise=noise)
        previous = frame.local2global
        targets = frame.targets.to(device)
        grad_backbone = config.backbone_grad(position, len(clip))
        if config.stage == 1:
            total, frame_parts, bev = _bev_pretraining_loss(model, inputs, state, targets, loss_config, grad_backbone)
            state = dataclasses.replace(state, bev=bev.detach())
        else:
            output = model.run_frame(inputs, state, with_seg=loss_config.use_seg_loss, backbone_grad=grad_backbone)
            result = frame_loss(output.decoder, output.seg_logits, output.num_detection, state.gt_track_ids,
                                targets, loss_config)
            total, frame_parts = result.total, dict(result.parts)
            tracks = training_tracks(result.assignment, output.scores.detach().cpu().numpy(), output.num_detection,
                                     targets.track_ids, config.track_score)
            state, _ = model.next_state(output, tracks.selection, keep_graph=not config.detach_tracks,
                                        gt_track_ids=tracks.gt_track_ids)
            frame_parts["tracks"] = float(len(state))
            frame_parts["fp_tracks"] = float(tracks.num_false_positive)
        for key, value in frame_parts.items():
            parts[key] = parts.get(key, 0.0) + value
        if total.requires_grad:
            if config.detach_tracks:
                (total * scale).backward()
            else:
                pending.append(total)
    if pending:
        (torch.stack(pending).sum() * scale).backward()
    return parts


def _bev_pretraining_loss(model: HisTrackMap, inputs: FrameInputs, state: TrackState, targets: FrameTargets,
                          loss_config: LossConfig, grad_backbone: bool
                          ) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
    """Stage 1: `(loss, parts, F_bev)` of one frame from the segmentation loss (no decoder)."""
    _, bev = model.encode(inputs, state, backbone_grad=grad_backbone)
    total, parts = seg_loss(model.seg_head(bev), targets.seg, loss_config)
    return total, parts, bev


def train_step(model: HisTrackMap, optimizer: torch.optim.Optimizer, clips: Sequence[Sequence[ClipFrame]],
               loss_config: LossConfig, config: TrainConfig, rng: np.random.Generator, *,
               device: torch.device | None = None) -> dict[str, float]:
    """One optimiser step on the mean gradient of `clips`; returns the loss parts per clip (mean)."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    parts: dict[str, float] = {}
    for clip in clips:
        for key, value in clip_backward(model, clip, loss_config, config, rng, scale=1.0 / len(clips),
                                        device=device).items():
            parts[key] = parts.get(key, 0.0) + value / len(clips)
    trainable = [p for p in model.parameters() if p.requires_grad and p.grad is not None]
    if trainable:
        if config.grad_clip > 0:
            parts["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(trainable, config.grad_clip))
        optimizer.step()
    return parts


@dataclass
class TrainResult:
    """What a run logged: the loss parts of every step and the validation results."""

    steps: list[dict[str, float]] = field(default_factory=list)
    validation: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0


def sample_step_clips(cache: SceneFrameCache, rng: np.random.Generator, config: TrainConfig) -> list[list[ClipFrame]]:
    """The `clips_per_step` clips of one step: a random scene each, a random clip of it."""
    clips = []
    for _ in range(config.clips_per_step):
        scene_index = int(rng.integers(len(cache.scenes)))
        positions = sample_clip(len(cache.scenes[scene_index].frames), rng, config.clip_frames, config.clip_span)
        clips.append(cache.clip(scene_index, positions))
    return clips


def train(model: HisTrackMap, cache: SceneFrameCache, config: TrainConfig, out: Path, *, fingerprint: str,
          resume: bool = False, device: torch.device | None = None, validation: Validation | None = None,
          extra: dict[str, Any] | None = None) -> TrainResult:
    """Train for `config.steps` steps, checkpointing to `out` every `save_every` steps and at the end.

    `validation(model)` runs every `val_every` steps and at the end; its results are logged and
    kept in the sidecar (`extra.validation`) with the loss curve's summary. `resume` continues the
    run saved at `out` (weights were loaded by the caller); a state of another stage or config is refused.
    """
    if not cache.scenes:
        raise ValueError("no training scene has frames")
    loss_config = apply_stage(model, config.stage, config.loss, prior_fusion=config.prior_fusion)
    optimizer = build_optimizer(model, config)
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    result = TrainResult()
    start = 0
    if resume:
        start, result = _resume(out, optimizer, rng, config)
    started = time.perf_counter() - result.seconds
    for step in range(start, config.steps):
        lr = set_learning_rate(optimizer, step, config)
        clips = sample_step_clips(cache, rng, config)
        parts = train_step(model, optimizer, clips, loss_config, config, rng, device=device)
        parts.update(step=step + 1, lr=lr, seconds=time.perf_counter() - started)
        result.steps.append(parts)
        if (step + 1) % config.log_every == 0 or step == start:
            log.info("stage %d step %d/%d (%.0f s): %s", config.stage, step + 1, config.steps, parts["seconds"],
                     " ".join(f"{k}={v:.4g}" for k, v in sorted(parts.items()) if k not in ("step", "seconds")))
        last = step + 1 == config.steps
        if validation is not None and ((config.val_every and (step + 1) % config.val_every == 0) or last):
            measured = {"step": step + 1, "seconds": time.perf_counter() - started, **validation(model)}
            result.validation.append(measured)
            log.info("stage %d step %d validation: %s", config.stage, step + 1,
                     " ".join(f"{k}={v:.4g}" for k, v in measured.items() if isinstance(v, float)))
        if (step + 1) % config.save_every == 0 or last:
            result.seconds = time.perf_counter() - started
            _save(out, model, optimizer, rng, config, fingerprint, step + 1, result, extra or {})
    return result


def _save(out: Path, model: HisTrackMap, optimizer: torch.optim.Optimizer, rng: np.random.Generator,
          config: TrainConfig, fingerprint: str, step: int, result: TrainResult, extra: dict[str, Any]) -> None:
    trainer = {"step": step, "numpy_rng": rng.bit_generator.state, "stage": config.stage,
               "train_config": config.to_json(), "seconds": result.seconds, "steps_log": result.steps,
               "validation": result.validation}
    save_checkpoint(out, model, data_fingerprint=fingerprint, step=step, optimizer=optimizer, trainer_state=trainer,
                    extra={**extra, "stage": config.stage, "train_config": config.to_json(),
                           "train_seconds": round(result.seconds, 1), "validation": result.validation})


def _resume(out: Path, optimizer: torch.optim.Optimizer, rng: np.random.Generator,
            config: TrainConfig) -> tuple[int, TrainResult]:
    trainer = load_training_state(training_state_path(out), optimizer)
    saved = TrainConfig.from_json(trainer.get("train_config", {"stage": -1})) if "train_config" in trainer else None
    if trainer.get("stage") != config.stage or saved is None or saved.identity() != config.identity():
        raise CheckpointError(f"{out}: its training state is of stage {trainer.get('stage')} with another "
                              f"configuration; --resume continues the same stage and config only")
    rng.bit_generator.state = trainer["numpy_rng"]
    step = int(trainer.get("step", 0))
    log.info("resumed %s at step %d", out, step)
    return step, TrainResult(steps=list(trainer.get("steps_log", [])), validation=list(trainer.get("validation", [])),
                             seconds=float(trainer.get("seconds", 0.0)))


__all__ = ["TrainResult", "Validation", "clip_backward", "sample_step_clips", "train", "train_step"]
