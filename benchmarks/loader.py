"""Training data loading off the critical path: clips per second with 0 vs N DataLoader workers.

    .venv/bin/python benchmarks/loader.py [--cache DIR] [--workers 0 2] [--clips 24] [--scenes 2]
                                          [--threads 1] [--no-train]

On the demo's nuScenes train split (6 cameras of 480x270 JPEGs per frame, its first `--scenes`
scenes extracted through the cached DAG) and the tiny network (96x160 inputs): 5-frame clips from
`histrackmap.training.loader` with nothing kept in memory, so every clip is decoded (30 JPEGs read,
resized, targets built). For each worker count it prints

- `loading`: clips/s of the loader alone, from its first batch on (the worker start-up, paid once
  per run, is printed apart);
- `training`: clips/s of loading plus a training step per clip (stage 3, AdamW, `--threads` torch
  threads), where workers decode the next clips while the step runs;

and the ratio of each to the 0-worker figure measured in the same run. Then, for scale, the time one
core takes to decode a clip of real nuScenes size (30 JPEGs of 1600x900, resized to the paper's
480x800). On a 2-core machine shared with other work the gain is bounded by the cores the step
leaves free, and the demo's small JPEGs make decoding a small part of a step.
"""

from __future__ import annotations

import argparse
import logging
import os
import time

import torch

from histrackmap.model.config import ModelConfig
from histrackmap.training.data import SceneFrameCache, TrainingScene
from histrackmap.training.loader import ClipSampler, clip_loader, noise_rng
from histrackmap.model.model import HisTrackMap
from histrackmap.training.parallel import FrameRunner
from histrackmap.training.schedule import TrainConfig, apply_stage, build_optimizer
from histrackmap.training.training import train_step
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages.demo_data import demo_datasets, run_demo_data
from pipelines.stages.extract import FRAMES_FILE
from pipelines.stages.gt_tracks import GT_FILE
from pipelines.stages.index import read_scenes, run_index
from pipelines.training import scene_pairs


def training_scenes(store: ArtifactStore, count: int) -> tuple[list[TrainingScene], str]:
    """The first `count` scenes of the demo's nuScenes train split, extracted (cached), and its image root."""
    demo = run_demo_data(store, 0)
    dataset = next(d for d in demo_datasets(demo, "train") if d.dataset == "nuscenes")
    plan = RunPlan(datasets=(dataset,))
    wanted = tuple(scene.scene_id for scene in read_scenes(run_index(store, dataset, plan.extract))[:count])
    result = run_plan(RunPlan(datasets=(dataset,), scenes=wanted), store, SyncExecutor(), progress=False)
    scenes = [TrainingScene.from_files(e.file(FRAMES_FILE), g.file(GT_FILE)) for e, g in scene_pairs(result)]
    return scenes, dataset.root


def clips_per_second(scenes: list[TrainingScene], root: str, workers: int, clips: int, train: bool) -> float:
    config = ModelConfig.tiny(rig="nuscenes")
    train_config = TrainConfig.for_stage(3, steps=clips, clips_per_step=1)
    sampler = ClipSampler([len(scene.frames) for scene in scenes], train_config)
    loader = clip_loader(SceneFrameCache(scenes, root, config, keep=False), sampler, workers=workers)
    step = None
    if train:
        torch.manual_seed(0)
        model = HisTrackMap(config)
        loss_config = apply_stage(model, 3, train_config.loss)
        optimizer = build_optimizer(model, train_config)
        runner = FrameRunner(model)

        def step(batch: list) -> None:  # noqa: ANN001
            train_step(model, optimizer, [clip.frames for clip in batch], loss_config, train_config,
                       [noise_rng(0, clip.key.sample) for clip in batch], runner=runner)

    start = time.perf_counter()
    first = None
    for batch in loader:
        if first is None:
            first = time.perf_counter()
        if step is not None:
            step(batch)
    end = time.perf_counter()
    return (clips - 1) / (end - first), first - start


def real_size_decode_s(repeats: int = 30) -> float:
    """Seconds one core takes to read and resize 30 JPEGs of 1600x900 (a 6-camera, 5-frame nuScenes clip)."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (900, 1600, 3), dtype=np.uint8), (9, 9), 3)
    data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
    cv2.setNumThreads(1)
    start = time.perf_counter()
    for _ in range(repeats):
        cv2.resize(cv2.imdecode(data, cv2.IMREAD_COLOR), (800, 480), interpolation=cv2.INTER_AREA)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=os.environ.get("HISTRACKMAP_CACHE", ".cache/histrackmap"))
    parser.add_argument("--workers", nargs="+", type=int, default=[0, 2], help="loader worker counts (first: baseline)")
    parser.add_argument("--clips", type=int, default=24, help="clips per measurement (default: %(default)s)")
    parser.add_argument("--scenes", type=int, default=2, help="demo train scenes to sample from (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the training step (default: %(default)s)")
    parser.add_argument("--no-train", action="store_true", help="loading figures only")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    scenes, root = training_scenes(ArtifactStore(args.cache), args.scenes)
    print(f"{len(scenes)} demo nuScenes scene(s), {sum(len(s.frames) for s in scenes)} frames, "
          f"{os.cpu_count()} cores, torch threads {args.threads}, {args.clips} clips per figure", flush=True)
    for kind, train in (("loading", False), ("training", True)):
        if train and args.no_train:
            continue
        baseline = None
        for workers in args.workers:
            rate, startup = clips_per_second(scenes, root, workers, args.clips, train)
            baseline = baseline or rate
            print(f"{kind}: {rate:.2f} clips/s with {workers} loader worker(s) (x{rate / baseline:.2f} of "
                  f"{args.workers[0]} workers; first batch after {startup:.2f} s)", flush=True)
    print(f"a real-size nuScenes clip (30 JPEGs of 1600x900 -> 480x800) decodes in {real_size_decode_s():.2f} s "
          "on one core here", flush=True)


if __name__ == "__main__":
    main()
