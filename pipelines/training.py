"""The `train` command's work: extract the training and held-out scenes (cached DAG runs), then one
`train` stage per dataset, and copy each checkpoint out (or into the package: `--ship`).

The demo schedule (`demo_train_config`) is what `make train-demo` runs and what ships in
`histrackmap/model/weights/`: the tiny network per camera rig, BEV pre-training (stage 1) then the
decoder on the frozen BEV (stage 2: many cheap steps, ending at its best validation), sized to at most
50 minutes on 2 shared CPU cores (issue 25).
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from histrackmap.fileio import atomic_copy
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.dag import RunPlan, RunResult, run_plan
from pipelines.executor import Executor
from pipelines.stages.common import DatasetRef
from pipelines.stages.train import LEARNING_FILE, WEIGHTS_FILE, TrainStageConfig, run_train

log = logging.getLogger("pipelines")

@dataclass(frozen=True)
class DemoSchedule:
    """Steps per stage of the demo training (0 skips a stage), their learning rates and batches.

    Departures from MapTracker's stage rules, for a backbone trained from scratch in CPU minutes
    (measured in issues 8 and 16, `benchmarks/bev_pretrain.py`, `benchmarks/ceilings.py`):
    stage 1 back-propagates every clip frame into the backbone (`stage1_backbone_grad`; MapTracker's
    first-and-last is for its pretrained ResNet) at a higher learning rate, one clip per step; stage 2
    (MapTracker's decoder warm-up on a frozen BEV, its 6 clips per step) reads the frozen encoder's
    output computed once per frame (`cache_bev`), so its steps cost the decoder only, and a step is
    one clip of 3 frames (issue 25: many cheap steps learn faster than MapTracker's 6 clips of 5) with
    the track gate (`LossConfig.track_gate`); stage 3 (joint) is optional; the training pose noise
    on the track propagation is `pose_noise_*` (MapTracker's 0.25 m / 0.08 rad moves a reference
    point ~1.2 m at 15 m range, more than the tiny decoder corrects).
    """

    stage1_steps: int = 1200
    stage1_lr: float = 2e-3
    stage1_backbone_grad: str = "all"
    stage2_steps: int = 1200
    stage2_clips_per_step: int = 6
    stage2_clip_frames: int = 5
    stage2_lr: float = 1e-3
    stage2_min_lr_ratio: float = 0.95  # the cosine's floor (MapTracker's stage 2: 0.95, nearly constant)
    stage2_track_gate: float = 0.0  # LossConfig.track_gate of stages 2 and 3 (0: MapTracker's rule)
    keep_best: bool = True  # stages 2 and 3 end with the weights of their best validation
    keep_best_metrics: tuple[str, ...] = ("mAP", "CmAP", "GmAP")  # "best": the mean of these (issue 25: not mAP alone)
    stage3_steps: int = 300
    lr: float = 5e-4  # stage 3
    clips_per_step: int = 1  # stages 1 and 3
    warmup_steps: int = 100
    pose_noise_t_m: float = 0.1
    pose_noise_r_rad: float = 0.02
    validations_per_stage: int = 2  # validation points of stages 2 and 3 (the learning curve; ~1 min each)
    prior_fusion: bool = True  # False: the ablation baseline (benchmarks/learning.py)


DEMO_SCHEDULES = {
    # issue 25: stage 2 is many cheap steps (1 clip of 3 frames, the track gate), validated 4 times and
    # ending at its best validation (the mean of mAP, C-mAP and G-mAP); no stage 3 (in an earlier ship it
    # took nuScenes from 0.232 to 0.208 and AV2 from 0.087 to 0.054). Training data: the grown demo
    # (`demo.DEMO_CONFIG`: nuScenes 48 train scenes, 1,920 frames; AV2 24 logs over 5 worlds, 912 frames;
    # at a short schedule 24 AV2 logs took val mAP from 0.076 to 0.323, benchmarks/train_data.py).
    # Stage 2 at lr 2e-3 decaying to 2 % (the decoder on the frozen learned BEV: 0.403 at 1,000 and 1,200
    # steps against 0.36 at 1e-3, benchmarks/results/issue26-decoder.json)
    "nuscenes": DemoSchedule(stage1_steps=800, stage2_steps=2400, stage2_clips_per_step=1, stage2_clip_frames=3,
                             stage2_lr=2e-3, stage2_min_lr_ratio=0.02, stage2_track_gate=0.05, stage3_steps=0,
                             validations_per_stage=4),
    "av2": DemoSchedule(stage1_steps=800, stage2_steps=2400, stage2_clips_per_step=1, stage2_clip_frames=3,
                        stage2_lr=2e-3, stage2_min_lr_ratio=0.02, stage2_track_gate=0.05, stage3_steps=0,
                        validations_per_stage=4),
}


def demo_train_config(dataset: str, schedule: DemoSchedule | None = None, *, seed: int = 0,
                      threads: int = 1) -> TrainStageConfig:
    """The tiny network for `dataset`'s cameras and its demo schedule (MapTracker's stage rules but for
    `DemoSchedule`'s departures)."""
    from histrackmap.model.config import ModelConfig
    from histrackmap.training.losses import LossConfig
    from histrackmap.training.schedule import TrainConfig

    schedule = schedule or DEMO_SCHEDULES[dataset]
    noise = {"pose_noise_t_m": schedule.pose_noise_t_m, "pose_noise_r_rad": schedule.pose_noise_r_rad}
    gated = LossConfig(track_gate=schedule.stage2_track_gate)
    per_stage = {
        1: {"lr": schedule.stage1_lr, "backbone_grad_frames": schedule.stage1_backbone_grad, "val_every": 0,
            "clips_per_step": schedule.clips_per_step},
        2: {"lr": schedule.stage2_lr, "min_lr_ratio": schedule.stage2_min_lr_ratio,
            "clips_per_step": schedule.stage2_clips_per_step, "cache_bev": True,
            "clip_frames": schedule.stage2_clip_frames, "keep_best": schedule.keep_best,
            "keep_best_metrics": schedule.keep_best_metrics, "loss": gated, **noise},
        3: {"lr": schedule.lr, "clips_per_step": schedule.clips_per_step, "keep_best": schedule.keep_best,
            "keep_best_metrics": schedule.keep_best_metrics, "loss": gated, **noise},
    }
    stages = []
    for stage, steps in ((1, schedule.stage1_steps), (2, schedule.stage2_steps), (3, schedule.stage3_steps)):
        if steps <= 0:
            continue
        extra = dict(per_stage[stage])
        if stage != 1:
            extra["val_every"] = max(1, steps // schedule.validations_per_stage)
        stages.append(TrainConfig.for_stage(stage, steps=steps, warmup_steps=schedule.warmup_steps, seed=seed + stage,
                                            prior_fusion=schedule.prior_fusion, save_every=steps, log_every=50,
                                            **extra))
    return TrainStageConfig(model=ModelConfig.tiny(rig=dataset), schedule=tuple(stages), threads=threads, seed=seed)


def scene_pairs(result: RunResult) -> list[tuple[ArtifactRef, ArtifactRef]]:
    """(extract, gt_tracks) of every scene that extracted cleanly."""
    return [(s.refs["extract"], s.refs["gt_tracks"]) for s in result.scenes
            if s.failure is None and "extract" in s.refs and "gt_tracks" in s.refs]


def train_datasets(store: ArtifactStore, executor: Executor, train_sets: list[DatasetRef],
                   held_out: dict[str, DatasetRef], configs: dict[str, TrainStageConfig], *, plan: RunPlan,
                   force: bool = False, progress: bool = True) -> dict[str, ArtifactRef]:
    """Extract each dataset's training (and held-out) split, then train one network per dataset.

    The train stages run side by side, each in its own process, as many at once as the cores allow
    their threads (`concurrent_trainings`): the demo's two tiny networks train with one thread each on
    2 cores in the time of the longer one (small tensors use a second thread poorly)."""
    jobs = []
    for dataset in train_sets:
        extracted = run_plan(dataclasses.replace(plan, datasets=(dataset,)), store, executor, progress=progress)
        if extracted.failures:
            raise ValueError(f"{dataset.dataset}/{dataset.split}: {len(extracted.failures)} scene(s) failed to extract "
                             f"({extracted.failures[0].describe()}); refusing to train on a partial split")
        val = held_out.get(dataset.dataset)
        val_pairs = []
        if val is not None:
            val_pairs = scene_pairs(run_plan(dataclasses.replace(plan, datasets=(val,)), store, executor,
                                             progress=progress))
        jobs.append((scene_pairs(extracted), val_pairs, dataset, configs[dataset.dataset]))
    trained: dict[str, ArtifactRef] = {}
    at_once = concurrent_trainings([config for *_, config in jobs])
    if at_once <= 1:
        refs = [run_train(store, pairs, val_pairs, dataset, config, force=force)
                for pairs, val_pairs, dataset, config in jobs]
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(at_once, mp_context=context, initializer=_log_like,
                                 initargs=(logging.getLogger("pipelines").getEffectiveLevel(),)) as pool:
            futures = [pool.submit(run_train, store, pairs, val_pairs, dataset, config, force=force)
                       for pairs, val_pairs, dataset, config in jobs]
            refs = [future.result() for future in futures]
    for (_, _, dataset, _), ref in zip(jobs, refs):
        log.info("train %s: %s %s", dataset.dataset, "trained" if ref.executed else "cached", ref.path)
        trained[dataset.dataset] = ref
    return trained


def concurrent_trainings(configs: list[TrainStageConfig], cores: int | None = None) -> int:
    """How many train stages run at once: as many as `cores` (default: this machine's) hold their
    threads, at most one per stage."""
    if not configs:
        return 1
    cores = cores or os.cpu_count() or 1
    return max(1, min(len(configs), cores // max(config.threads for config in configs)))


def _log_like(level: int) -> None:
    """A training process logs as the command does (it starts with no handler: spawn)."""
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)-5s %(processName)s %(message)s",
                        datefmt="%H:%M:%S")


def copy_checkpoint(ref: ArtifactRef, target: Path) -> Path:
    """Copy a train artifact's weights, sidecar and learning curve to `target` (.safetensors)."""
    from histrackmap.model.checkpoint import sidecar_path

    atomic_copy(ref.file(WEIGHTS_FILE), target)
    atomic_copy(sidecar_path(ref.file(WEIGHTS_FILE)), sidecar_path(target))
    atomic_copy(ref.file(LEARNING_FILE), target.with_name(target.stem + ".learning.json"))
    return target


__all__ = ["DEMO_SCHEDULES", "DemoSchedule", "concurrent_trainings", "copy_checkpoint", "demo_train_config", "scene_pairs", "train_datasets"]
