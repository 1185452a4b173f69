"""The training loop of HisTrackMap: clips, MapTracker's track queries, steps, checkpoints, validation.

A step averages the gradients of `clips_per_step` clips (the batch). A clip starts with an empty
track state; per frame the network runs, the frame's loss is taken (`losses.frame_loss`) and summed
over the clip (MapTracker), and the next state keeps the queries MapTracker's rule selects
(`track_queries.training_tracks`: matched queries with S >= 0.4 follow their GT instance, unmatched
ones with S >= 0.4 become false-positive tracks trained towards "no object", unless they repeat a
kept query: inference's duplicate suppression, `ModelConfig.duplicate_m`). The track propagation
(reference points and history maps) is perturbed by the training pose noise; the BEV memory uses
the true motion. Track queries and the BEV memory are detached between frames (MapTracker), so
each frame's graph is back-propagated as soon as its loss is known. Stage 1 (BEV pre-training)
runs the encoder and the seg head only.

Which clips a step trains on, and their pose noise, are functions of the seed, the step and the
clip's slot in the global batch (`loader.ClipSampler`, epochs of every frame); the clips are decoded
in DataLoader workers when asked (`loader.clip_loader`). With several processes (`parallel`,
torchrun) each rank trains on its slots of the global batch and DistributedDataParallel averages
the gradients once per step; rank 0 validates, logs and writes the checkpoint (with every rank's
torch generator). A resumed run continues exactly where the saved one was: weights, optimizer,
each rank's generators, and the sampler restarts at the saved step.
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
from histrackmap.model.denoising import noised_queries
from histrackmap.training.data import ClipFrame, SceneFrameCache
from histrackmap.model.geometry import denormalize_points
from histrackmap.model.inputs import ego_motion_between, inputs_from_images
from histrackmap.training.loader import ClipSampler, EpochPlan, clip_loader, noise_rng
from histrackmap.training.losses import LossConfig, frame_loss, seg_loss
from histrackmap.model.model import HisTrackMap, TrackState
from histrackmap.training.parallel import FrameRunner, Parallel, rank_seed, rng_state
from histrackmap.training.schedule import TrainConfig, apply_stage, build_optimizer, set_learning_rate
from histrackmap.training.track_queries import training_tracks

log = logging.getLogger(__name__)

Validation = Callable[[HisTrackMap], dict[str, Any]]


def clip_backward(model: HisTrackMap, clip: Sequence[ClipFrame], loss_config: LossConfig, config: TrainConfig,
                  rng: np.random.Generator, *, scale: float = 1.0, device: torch.device | None = None,
                  runner: FrameRunner | None = None, sync: bool = True) -> dict[str, float]:
    """Run one clip and back-propagate `scale` x its loss (summed over its frames).

    `runner`: how the network is called (default: directly, at `config.precision`); with several
    processes, the clip's last backward all-reduces the step's gradients when `sync` (the step's last clip).
    Returns the loss parts summed over the frames (before `scale`), and for stages 2 and 3 `tracks` /
    `fp_tracks`: how many track queries (of them false-positive ones) the frames propagated.
    """
    runner = runner or FrameRunner(model, precision=config.precision)
    state = TrackState.empty(model.config, device=device)
    parts: dict[str, float] = {}
    pending: list[torch.Tensor] = []
    previous = None
    for position, frame in enumerate(clip):
        noise = planar_pose_noise(rng, config.pose_noise_t_m, config.pose_noise_r_rad) if position else None
        inputs = inputs_from_images(frame.images, ego_motion_between(frame.local2global, previous), device=device,
                                    history_noise=noise, track_noise=noise, features=frame.features)
        previous = frame.local2global
        targets = frame.targets.to(device)
        if config.stage != 1 and model.config.denoise_groups and len(targets):
            net = model.config
            inputs = dataclasses.replace(inputs, denoise=noised_queries(
                targets.points, targets.class_ids, net.denoise_groups, net.denoise_shift_m, net.denoise_point_m,
                net.denoise_label_flip, net.roi, rng, net.num_classes))
        grad_backbone = config.backbone_grad(position, len(clip))
        last = sync and position == len(clip) - 1
        with runner.frame(sync=last):
            if config.stage == 1:  # BEV pre-training: the encoder and the seg head only
                seg_logits, bev = runner(inputs, state, bev_only=True, with_seg=True, backbone_grad=grad_backbone)
                total, frame_parts = seg_loss(seg_logits, targets.seg, loss_config)
                state = state.with_memory(bev)
            else:
                output = runner(inputs, state, bev_only=False, with_seg=loss_config.use_seg_loss,
                                backbone_grad=grad_backbone)
                result = frame_loss(output.decoder, output.seg_logits, output.num_detection, state.gt_track_ids,
                                    targets, loss_config, aux_repeats=model.config.aux_repeats)
                total, frame_parts = result.total, dict(result.parts)
                last_layer = output.decoder
                tracks = training_tracks(result.assignment, output.scores.detach().cpu().numpy(),
                                         output.num_detection, targets.track_ids, config.track_score,
                                         points_m=denormalize_points(last_layer.points[-1].detach(), model.config.roi),
                                         class_ids=last_layer.logits[-1].detach().argmax(-1).cpu().numpy(),
                                         duplicate_m=model.config.duplicate_m)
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
            elif last and runner.distributed:
                raise RuntimeError("the step's last frame has no trainable loss: the ranks cannot all-reduce")
    if pending:
        (torch.stack(pending).sum() * scale).backward()
    return parts


def train_step(model: HisTrackMap, optimizer: torch.optim.Optimizer, clips: Sequence[Sequence[ClipFrame]],
               loss_config: LossConfig, config: TrainConfig,
               rng: np.random.Generator | Sequence[np.random.Generator], *, device: torch.device | None = None,
               runner: FrameRunner | None = None) -> dict[str, float]:
    """One optimiser step on the mean gradient of `clips` (and, with several processes, of every
    rank's: `runner`); returns the loss parts per clip (mean). `rng`: the pose-noise generator of
    every clip, or one per clip."""
    rngs = list(rng) if isinstance(rng, Sequence) else [rng] * len(clips)
    if len(rngs) != len(clips):
        raise ValueError(f"train_step: {len(rngs)} generators for {len(clips)} clips")
    runner = runner or FrameRunner(model, precision=config.precision)
    model.train()
    optimizer.zero_grad(set_to_none=True)
    parts: dict[str, float] = {}
    for index, (clip, clip_rng) in enumerate(zip(clips, rngs)):
        for key, value in clip_backward(model, clip, loss_config, config, clip_rng, scale=1.0 / len(clips),
                                        device=device, runner=runner, sync=index == len(clips) - 1).items():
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
    kept_step: int | None = None  # `keep_best`: the step whose weights the stage ended with


@dataclass
class BestWeights:
    """`keep_best`: the weights (a CPU copy) of the best validation score seen so far and its step."""

    score: float = float("-inf")
    step: int = 0
    state: dict[str, torch.Tensor] | None = None

    def offer(self, model: HisTrackMap, step: int, score: float) -> None:
        """Keep `model`'s weights when `score` beats the best (ties keep the earlier step)."""
        if score > self.score:
            self.score, self.step = score, step
            self.state = {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}

    def restore(self, model: HisTrackMap, step: int) -> int:
        """Load the best weights into `model` unless they are those of `step`; returns the kept step."""
        if self.state is None or self.step == step:
            return step
        model.load_state_dict(self.state)
        return self.step


def validation_score(measured: dict[str, Any], metrics: tuple[str, ...]) -> float:
    """`keep_best`'s score of one validation: the mean of `metrics` (a validation that did not measure
    one of them is refused: it would rank every point alike)."""
    missing = [m for m in metrics if not isinstance(measured.get(m), (int, float))]
    if missing:
        raise ValueError(f"keep_best ranks validations by {', '.join(metrics)}, but the validation measured "
                         f"no {', '.join(missing)} (it has {', '.join(sorted(measured))})")
    return sum(float(measured[m]) for m in metrics) / len(metrics)


def train(model: HisTrackMap, cache: SceneFrameCache, config: TrainConfig, out: Path, *, fingerprint: str,
          resume: bool = False, validation: Validation | None = None,
          extra: dict[str, Any] | None = None, loader_workers: int = 0,
          parallel: Parallel | None = None, stop_after: int | None = None) -> TrainResult:
    """Train for `config.steps` steps, checkpointing to `out` every `save_every` steps and at the end.

    `validation(model)` runs every `val_every` steps and at the end; its results are logged and
    kept in the sidecar (`extra.validation`) with the loss curve's summary. `resume` continues the
    run saved at `out` (weights, optimizer, every rank's RNG); a state of another stage, config or
    number of processes is refused. `loader_workers`: DataLoader processes decoding the clips
    (`histrackmap.training.loader`). `parallel`: this process's rank among several (torchrun) and its
    device (default: one process on the CPU); rank 0 alone validates, logs and writes the checkpoint.
    `stop_after`: return after that many steps of the schedule (a probe of its first steps: the
    learning rate, the clips and the noise are those of the whole run; nothing is saved unless a save
    step is among them).
    `config.keep_best` (with `validation`): the stage ends with the weights of its best validation score
    (the mean of `config.keep_best_metrics`)
    (`TrainResult.kept_step`; the validations of this process only: a resumed run forgets earlier ones).
    """
    if not cache.scenes:
        raise ValueError("no training scene has frames")
    parallel = parallel or Parallel()
    device = parallel.device
    if parallel.distributed and not config.detach_tracks:
        raise ValueError("data-parallel training back-propagates frame by frame: it needs detach_tracks")
    loss_config = apply_stage(model, config.stage, config.loss, prior_fusion=config.prior_fusion)
    optimizer = build_optimizer(model, config)
    if config.cache_bev:  # stage 2: the frozen encoder runs once per frame, the steps run the decoder only
        from histrackmap.training.features import encode_frames

        started = time.perf_counter()
        cache = cache.with_features(encode_frames(model, cache, device=device))
        if parallel.is_main:
            log.info("stage 2: BEV features of %d frames computed once in %.1f s", len(cache.features or {}),
                     time.perf_counter() - started)
    torch.manual_seed(rank_seed(config.seed, parallel.rank))
    runner = FrameRunner(model, parallel, precision=config.precision)
    result = TrainResult()
    start = 0
    if resume:
        start, result = _resume(out, model, optimizer, config, parallel)
    sampler = ClipSampler([len(scene.frames) for scene in cache.scenes], config, rank=parallel.rank,
                          world_size=parallel.world_size, start_step=start)
    plan = sampler.plan
    loader = clip_loader(cache, sampler, workers=loader_workers, pin_memory=parallel.device.type == "cuda") \
        if start < config.steps else []
    if parallel.is_main:
        log.info("stage %d: %d steps = %.2f epochs of %d samples, global batch %d (%d process(es) x %d clips), %s",
                 config.stage, config.steps, plan.epoch(config.steps), plan.samples_per_epoch, plan.global_batch,
                 parallel.world_size, config.clips_per_step, config.precision)
    started = time.perf_counter() - result.seconds
    best = BestWeights()
    for step, batch in zip(range(start, config.steps if stop_after is None else min(stop_after, config.steps)),
                           loader):
        lr = set_learning_rate(optimizer, step, config)
        rngs = [noise_rng(config.seed, clip.key.sample) for clip in batch]
        parts = train_step(model, optimizer, [clip.frames for clip in batch], loss_config, config, rngs,
                           device=device, runner=runner)
        parts = parallel.mean(parts)
        parts.update(step=step + 1, lr=lr, seconds=time.perf_counter() - started, epoch=plan.epoch(step + 1))
        result.steps.append(parts)
        if parallel.is_main and ((step + 1) % config.log_every == 0 or step == start):
            log.info("stage %d step %d/%d epoch %.2f/%.2f (%.0f s): %s", config.stage, step + 1, config.steps,
                     parts["epoch"], plan.epoch(config.steps), parts["seconds"],
                     " ".join(f"{k}={v:.4g}" for k, v in sorted(parts.items())
                              if k not in ("step", "seconds", "epoch")))
        last = step + 1 == config.steps
        if validation is not None and ((config.val_every and (step + 1) % config.val_every == 0) or last):
            if parallel.is_main:
                measured = {"step": step + 1, "seconds": time.perf_counter() - started, **validation(model)}
                result.validation.append(measured)
                if config.keep_best:
                    best.offer(model, step + 1, validation_score(measured, config.keep_best_metrics))
                log.info("stage %d step %d validation: %s", config.stage, step + 1,
                         " ".join(f"{k}={v:.4g}" for k, v in measured.items() if isinstance(v, float)))
            parallel.barrier()
        if last and config.keep_best and parallel.is_main:
            result.kept_step = best.restore(model, step + 1)
            if result.kept_step != step + 1:
                log.info("stage %d: ends with the weights of step %d (best validation %s %.4f)", config.stage,
                         result.kept_step, " + ".join(config.keep_best_metrics), best.score)
        if (step + 1) % config.save_every == 0 or last:
            result.seconds = time.perf_counter() - started
            rng_states = parallel.all_gather(rng_state(parallel.device))
            if parallel.is_main:
                _save(out, model, optimizer, config, fingerprint, step + 1, result, extra or {}, rng_states, plan)
    return result


def _save(out: Path, model: HisTrackMap, optimizer: torch.optim.Optimizer, config: TrainConfig, fingerprint: str,
          step: int, result: TrainResult, extra: dict[str, Any], rng_states: list[dict[str, torch.Tensor]],
          plan: EpochPlan) -> None:
    """Rank 0: weights, the training state (with every rank's torch RNG) and the sidecar, atomically."""
    world_size = len(rng_states)
    trainer = {"step": step, "stage": config.stage, "train_config": config.to_json(), "seconds": result.seconds,
               "steps_log": result.steps, "validation": result.validation, "world_size": world_size}
    save_checkpoint(out, model, data_fingerprint=fingerprint, step=step, optimizer=optimizer, trainer_state=trainer,
                    rng_states=rng_states,
                    extra={**extra, "stage": config.stage, "train_config": config.to_json(),
                           "train_seconds": round(result.seconds, 1), "validation": result.validation,
                           "kept_step": result.kept_step,
                           "world_size": world_size, **plan.to_json(step)})


def _resume(out: Path, model: HisTrackMap, optimizer: torch.optim.Optimizer, config: TrainConfig,
            parallel: Parallel) -> tuple[int, TrainResult]:
    path = training_state_path(out)
    # one read: optimizer, generators and the weights (the state is complete on its own: written first, atomically)
    trainer = load_training_state(path, optimizer, rank=parallel.rank, device=parallel.device, model=model)
    saved = TrainConfig.from_json(trainer["train_config"]) if "train_config" in trainer else None
    if trainer.get("stage") != config.stage or saved is None or saved.identity() != config.identity():
        raise CheckpointError(f"{out}: its training state is of stage {trainer.get('stage')} with another "
                              f"configuration; --resume continues the same stage and config only")
    saved_world = int(trainer.get("world_size", 1))
    if saved_world != parallel.world_size:
        raise CheckpointError(f"{out}: the run was saved by {saved_world} process(es), this one has "
                              f"{parallel.world_size}; --resume continues with the same number (the global batch "
                              "and every rank's random state depend on it)")
    step = int(trainer.get("step", 0))
    if parallel.is_main:
        log.info("resumed %s at step %d", out, step)
    return step, TrainResult(steps=list(trainer.get("steps_log", [])), validation=list(trainer.get("validation", [])),
                             seconds=float(trainer.get("seconds", 0.0)))


__all__ = ["BestWeights", "TrainResult", "Validation", "clip_backward", "train", "train_step"]
