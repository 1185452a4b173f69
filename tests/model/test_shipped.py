"""The shipped demo networks are what their sidecars say: the demo schedule of this code, on the demo's
train scenes, and a re-run of their first training steps on regenerated demo data gives the losses
their sidecar recorded."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from histrackmap.model.checkpoint import load_checkpoint, sidecar_path
from histrackmap.model.shipped import demo_checkpoint
from histrackmap.synthetic.demo import DemoConfig, av2_log_ids, nuscenes_scene_names
from pipelines.training import demo_train_config

DATASETS = ("nuscenes", "av2")
MAX_BYTES = 10 * 1024 * 1024


def _sidecar(dataset: str) -> dict:
    return json.loads(sidecar_path(demo_checkpoint(dataset)).read_text())


@pytest.mark.parametrize("dataset", DATASETS)
def test_the_shipped_network_loads_and_its_sidecar_describes_the_demo_schedule(dataset: str) -> None:
    path = demo_checkpoint(dataset)
    model, info = load_checkpoint(path)  # refuses weights whose sha256 differs from the sidecar's
    size = path.stat().st_size + sidecar_path(path).stat().st_size
    assert size <= MAX_BYTES
    made_by = info.extra["made_by"]
    expected = demo_train_config(dataset)
    assert made_by["dataset"] == dataset and made_by["split"] == "train"
    from histrackmap.model.schedule import TrainConfig

    # compared as configs: a field added later with the default that trained them reads back as it
    assert [TrainConfig.from_json(stage) for stage in made_by["schedule"]] == list(expected.schedule)
    assert made_by["seed"] == expected.seed and made_by["threads"] == expected.threads
    demo = DemoConfig()
    scenes = (nuscenes_scene_names(0, demo.nuscenes_train, demo.nuscenes_val) if dataset == "nuscenes"
              else av2_log_ids(0, demo.av2_train, demo.av2_val))["train"]
    assert made_by["scenes"] == sorted(scenes)
    last_stage = expected.schedule[-1].stage
    assert info.extra["stage"] == last_stage and info.step == expected.schedule[-1].steps
    switches = ("use_class_embedding", "use_pv_prior", "use_bev_prior")  # set by the last stage
    assert dataclasses.replace(model.config, **{n: getattr(expected.model, n) for n in switches}) == expected.model
    assert info.extra["validation"], "the sidecar carries the validation curve"


@pytest.mark.slow
def test_a_rerun_of_the_first_steps_reproduces_the_recorded_losses(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Regenerate the demo data (seed 0), extract the nuScenes train split through the DAG, check the
    data fingerprint, and re-run the first steps of the schedule from the recorded seed."""
    from histrackmap.model.data import SceneFrameCache, TrainingScene, files_fingerprint
    from histrackmap.model.loader import SAMPLER_VERSION, ClipSampler, noise_rng, step_clips
    from histrackmap.model.model import HisTrackMap
    from histrackmap.model.schedule import apply_stage, build_optimizer, set_learning_rate
    from histrackmap.model.training import train_step
    from pipelines.cache import ArtifactStore
    from pipelines.dag import RunPlan, run_plan
    from pipelines.executor import SyncExecutor
    from pipelines.stages.demo_data import demo_datasets, run_demo_data
    from pipelines.stages.extract import FRAMES_FILE
    from pipelines.stages.gt_tracks import GT_FILE
    from pipelines.stages.train import PROBE_STEPS
    from pipelines.training import scene_pairs

    sidecar = _sidecar("nuscenes")
    if sidecar["extra"]["made_by"].get("sampler") != SAMPLER_VERSION:
        pytest.skip("the shipped networks were trained with another clip sampler (before the epoch sampler of "
                    "histrackmap.model.loader): `make train-demo` re-ships them")
    store = ArtifactStore(_demo_cache(tmp_path_factory))
    demo = run_demo_data(store, 0)
    train_set = next(d for d in demo_datasets(demo, "train") if d.dataset == "nuscenes")
    pairs = scene_pairs(run_plan(RunPlan(datasets=(train_set,)), store, SyncExecutor(), progress=False))
    files = sorted(((e.meta["scene_id"], e.file(FRAMES_FILE), g.file(GT_FILE)) for e, g in pairs),
                   key=lambda entry: entry[0])
    assert files_fingerprint(files) == sidecar["training_data_fingerprint"]
    config = demo_train_config("nuscenes")
    stage = config.schedule[0]
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    model = HisTrackMap(config.model)
    cache = SceneFrameCache([TrainingScene.from_files(f, g) for _, f, g in files], train_set.root_path, model.config)
    loss_config = apply_stage(model, stage.stage, stage.loss, prior_fusion=stage.prior_fusion)
    optimizer = build_optimizer(model, stage)
    torch.manual_seed(stage.seed)
    sampler = ClipSampler([len(scene.frames) for scene in cache.scenes], stage)
    losses = []
    for step in range(PROBE_STEPS):  # as histrackmap.model.training.train does, in one process
        set_learning_rate(optimizer, step, stage)
        batch = step_clips(cache, sampler, step)
        losses.append(train_step(model, optimizer, [clip.frames for clip in batch], loss_config, stage,
                                 [noise_rng(stage.seed, clip.key.sample) for clip in batch])["total"])
    assert losses == pytest.approx(sidecar["extra"]["probe_losses"], rel=1e-4)


def _demo_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The developer's cache when it already holds the demo data (read only: the same bytes by key),
    else a fresh one."""
    from pipelines.cache import ArtifactStore
    from pipelines.stages.demo_data import demo_key_exists

    local = Path(__file__).resolve().parents[2] / ".cache" / "histrackmap"
    if local.is_dir() and demo_key_exists(ArtifactStore(local), 0):
        return local
    return tmp_path_factory.mktemp("demo-cache")
