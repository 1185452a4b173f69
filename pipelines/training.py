"""The `train` command's work: extract the training and held-out scenes (cached DAG runs), then one
`train` stage per dataset, and copy each checkpoint out (or into the package: `--ship`).

The demo schedule (`demo_train_config`) is what `make train-demo` runs and what ships in
`histrackmap/model/weights/`: the tiny network per camera rig, BEV pre-training (stage 1) then joint
training (stage 3) with MapTracker's rules, sized to about 30 minutes on 2 CPU cores.
"""

from __future__ import annotations

import dataclasses
import logging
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
    """Steps per stage of the demo training (0 skips a stage), their learning rates and clip batch.

    Departures from MapTracker's stage rules, for a backbone trained from scratch on CPU minutes:
    stage 1 back-propagates every clip frame into the backbone (`stage1_backbone_grad`; MapTracker's
    first-and-last is for its pretrained ResNet) at twice the learning rate; one clip per step.
    Measured on the demo (issue 8): after 300 stage-1 steps the BEV segmentation is the average road
    whatever the images; after 1,200 it follows the images on held-out scenes.
    """

    stage1_steps: int = 1200
    stage1_lr: float = 2e-3
    stage1_backbone_grad: str = "all"
    stage2_steps: int = 0
    stage3_steps: int = 800
    lr: float = 1e-3  # stages 2 and 3
    clips_per_step: int = 1
    warmup_steps: int = 100
    validations_per_stage: int = 4  # validation points of stages 2 and 3 (the learning curve)
    prior_fusion: bool = True  # False: the ablation baseline (benchmarks/learning.py)


DEMO_SCHEDULES = {
    "nuscenes": DemoSchedule(),
    "av2": DemoSchedule(stage1_steps=500, stage3_steps=400),  # 2 training logs, 76 frames: a smaller budget
}


def demo_train_config(dataset: str, schedule: DemoSchedule | None = None, *, seed: int = 0,
                      threads: int = 2) -> TrainStageConfig:
    """The tiny network for `dataset`'s cameras and its demo schedule (MapTracker's stage rules but for
    `DemoSchedule`'s departures)."""
    from histrackmap.model.config import ModelConfig
    from histrackmap.model.schedule import TrainConfig

    schedule = schedule or DEMO_SCHEDULES[dataset]
    stages = []
    for stage, steps in ((1, schedule.stage1_steps), (2, schedule.stage2_steps), (3, schedule.stage3_steps)):
        if steps <= 0:
            continue
        extra = ({"lr": schedule.stage1_lr, "backbone_grad_frames": schedule.stage1_backbone_grad, "val_every": 0}
                 if stage == 1 else {"lr": schedule.lr, "val_every": max(1, steps // schedule.validations_per_stage)})
        stages.append(TrainConfig.for_stage(stage, steps=steps, clips_per_step=schedule.clips_per_step,
                                            warmup_steps=schedule.warmup_steps, seed=seed + stage,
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
    """Extract each dataset's training (and held-out) split and train its network."""
    trained: dict[str, ArtifactRef] = {}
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
        ref = run_train(store, scene_pairs(extracted), val_pairs, dataset, configs[dataset.dataset], force=force)
        log.info("train %s: %s %s", dataset.dataset, "trained" if ref.executed else "cached", ref.path)
        trained[dataset.dataset] = ref
    return trained


def copy_checkpoint(ref: ArtifactRef, target: Path) -> Path:
    """Copy a train artifact's weights, sidecar and learning curve to `target` (.safetensors)."""
    from histrackmap.model.checkpoint import sidecar_path

    atomic_copy(ref.file(WEIGHTS_FILE), target)
    atomic_copy(sidecar_path(ref.file(WEIGHTS_FILE)), sidecar_path(target))
    atomic_copy(ref.file(LEARNING_FILE), target.with_name(target.stem + ".learning.json"))
    return target


__all__ = ["DEMO_SCHEDULES", "DemoSchedule", "copy_checkpoint", "demo_train_config", "scene_pairs", "train_datasets"]
