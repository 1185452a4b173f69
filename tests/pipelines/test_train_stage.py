"""The `train` stage: a cached, content-addressed training run on the pipeline's own artifacts, and
a build that runs its checkpoint, on a small demo (seconds)."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from histrackmap.model.checkpoint import load_checkpoint, sidecar_path
from histrackmap.model.config import ModelConfig
from histrackmap.training.schedule import TrainConfig
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan
from pipelines.executor import SyncExecutor
from pipelines.stages.demo_data import demo_datasets, run_demo_data
from pipelines.stages.train import LEARNING_FILE, WEIGHTS_FILE, TrainStageConfig
from pipelines.training import train_datasets

demo = pytest.importorskip("histrackmap.synthetic.demo")


@pytest.fixture(scope="module")
def small_demo(tmp_path_factory):
    store = ArtifactStore(tmp_path_factory.mktemp("cache"))
    config = demo.DemoConfig(nuscenes_train=1, nuscenes_val=1, nuscenes_keyframes=4, nuscenes_image_size=(96, 54),
                             av2_train=1, av2_val=1, av2_sweeps=9, av2_image_scale=0.05, world_grid=(3, 3))
    return store, run_demo_data(store, 0, config)


def _config(**changes) -> TrainStageConfig:
    """A narrow network on 64x32 images and 3 m BEV cells, one stage-1 step, two stage-3 steps."""
    network = dataclasses.replace(
        ModelConfig.tiny(), name="test", image_height=32, image_width=64, bev_cell_m=3.0, backbone_widths=(8, 16, 16, 16),
        backbone_stem_channels=8, norm_groups=4, fpn_channels=16, bev_channels=16, bev_heads=2, bev_ffn_channels=32,
        num_queries=10, decoder_channels=32, decoder_heads=2, decoder_ffn_channels=64, fusion_heads=2,
        fusion_max_samples=16)
    stages = (TrainConfig.for_stage(1, steps=1, clips_per_step=1, clip_frames=2, clip_span=3, val_every=0),
              TrainConfig.for_stage(3, steps=2, clips_per_step=1, clip_frames=2, clip_span=3, val_every=1))
    return dataclasses.replace(TrainStageConfig(model=network, schedule=stages, threads=1,
                                                val_metrics=("map", "cmap")), **changes)


def test_train_stage_is_cached_and_keyed_by_what_the_weights_depend_on(small_demo):
    store, ref = small_demo
    torch.set_num_threads(1)
    train_set = next(d for d in demo_datasets(ref, "train") if d.dataset == "nuscenes")
    held_out = {d.dataset: d for d in demo_datasets(ref, "val")}
    plan = RunPlan(datasets=(train_set,))

    def run(config: TrainStageConfig):  # noqa: ANN202
        return train_datasets(store, SyncExecutor(), [train_set], held_out, {"nuscenes": config}, plan=plan,
                              progress=False)["nuscenes"]

    first = run(_config())
    assert first.executed
    model, info = load_checkpoint(first.file(WEIGHTS_FILE))
    assert info.step == 2 and info.extra["stage"] == 3
    made_by = info.extra["made_by"]
    assert made_by["scenes"] == list(ref.meta["scenes"]["nuscenes"]["train"]) and made_by["threads"] == 1
    assert len(info.extra["probe_losses"]) == 1  # the first steps of stage 1, which has one
    assert [v["stage"] for v in info.extra["validation"]] == [3, 3]  # every step of stage 3, none in stage 1
    assert {"mAP", "CmAP"} <= set(info.extra["validation"][-1])
    learning = json.loads(first.file(LEARNING_FILE).read_text())
    assert [s["stage"] for s in learning["stages"]] == [1, 3] and len(learning["stages"][1]["steps"]) == 2
    assert not sidecar_path(first.file(WEIGHTS_FILE)).with_name("model.train.safetensors").exists()
    again = run(_config())
    assert not again.executed and again.key == first.key  # nothing changed: nothing trained
    other_seed = run(_config(seed=1))
    assert other_seed.key != first.key
    assert model.config.use_bev_prior and not model.config.use_pv_prior  # the last stage's fusion
