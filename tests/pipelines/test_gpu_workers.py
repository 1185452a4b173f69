"""Inference at scale: a `dask scheduler` on loopback with one worker offering GPU=1 and one not;
predict tasks asked to need GPU=1 run on the first only, which loads the checkpoint once."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from histrackmap.metrics import MetricsConfig
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import DistributedExecutor, SchedulerError
from pipelines.stages.common import DatasetRef
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import FileRef, PredictConfig
from pipelines.stages.report import ReportConfig

GPU = (("GPU", 1.0),)


def _checkpoint(tmp_path: Path) -> Path:
    import torch

    from histrackmap.model.checkpoint import save_checkpoint
    from histrackmap.model.config import ModelConfig
    from histrackmap.model.model import HisTrackMap

    torch.manual_seed(0)
    config = dataclasses.replace(
        ModelConfig.tiny(), name="test", image_height=32, image_width=64, bev_cell_m=3.0,
        backbone_widths=(8, 16, 16, 16), backbone_stem_channels=8, norm_groups=4, fpn_channels=16,
        bev_channels=16, bev_heads=2, bev_points_per_level=4, bev_ffn_channels=32, num_queries=4,
        decoder_channels=32, decoder_heads=2, decoder_ffn_channels=64, fusion_heads=2, fusion_max_samples=16)
    path = tmp_path / "model.safetensors"
    save_checkpoint(path, HisTrackMap(config), data_fingerprint="test")
    return path


def _plan(root: Path, checkpoint: Path, resources: tuple[tuple[str, float], ...]) -> RunPlan:
    predict = PredictConfig("histrackmap", checkpoint=FileRef.of_checkpoint(checkpoint), device="auto")
    return RunPlan(datasets=(DatasetRef("nuscenes", str(root), "mini_val"),), predict=predict,
                   merge=MergeStageConfig(), evaluate=EvaluateConfig(MetricsConfig(cmap_derive_track_ids="never")),
                   report=ReportConfig(predictor="histrackmap", splits=(("nuscenes", "mini_val"),)),
                   predict_resources=resources)


@pytest.mark.slow
def test_predict_runs_only_on_the_gpu_worker_which_loads_the_checkpoint_once(gpu_cluster, nuscenes_root, tmp_path):
    from distributed import get_task_stream

    from histrackmap.model.predictor import load_counts

    client, gpu, cpu = gpu_cluster
    checkpoint = _checkpoint(tmp_path)
    plan = _plan(nuscenes_root, checkpoint, GPU)
    store = ArtifactStore(tmp_path / "cache")
    executor = DistributedExecutor(client)
    with get_task_stream(client) as stream:
        first = run_plan(plan, store, executor, progress=False)
        again = run_plan(dataclasses.replace(plan, force=frozenset({"predict"})), store, executor, progress=False)
    assert first.ok and again.ok, (first.failures, again.failures)
    assert first.executed_by_stage["predict"] == again.executed_by_stage["predict"] == 2
    ran = [(task["key"], task["worker"]) for task in stream.data]
    predicted = [worker for key, worker in ran if str(key).startswith("predict|")]
    assert len(predicted) == 4 and set(predicted) == {gpu}
    assert {worker for key, worker in ran if not str(key).startswith("predict|")} <= {gpu, cpu}
    counts = client.run(load_counts)  # per worker: checkpoint -> times read from disk
    assert counts[gpu] == {str(checkpoint.resolve()): 1}  # 4 scenes' predict tasks, one load
    assert str(checkpoint.resolve()) not in counts[cpu]
    assert all(scene.refs["predict"].meta["device"] == "cpu" for scene in first.scenes)  # auto: no GPU here
    # a resource no worker offers is a clear error, not a run waiting forever
    with pytest.raises(SchedulerError, match="TPU=1"):
        run_plan(dataclasses.replace(plan, predict_resources=(("TPU", 1.0),), force=frozenset({"predict"})), store,
                 executor, progress=False)


def test_predict_resources_need_a_cluster_and_device_needs_the_network(nuscenes_root, tmp_path, capsys):
    from pipelines.cli import main

    argv = ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main([*argv, "--predictor", "simulate", "--scheduler", "sync", "--predict-resources", "GPU=1"]) == 2
    assert "--predict-resources places predict tasks" in capsys.readouterr().err
    assert main([*argv, "--predictor", "simulate", "--scheduler", "tcp://127.0.0.1:1", "--predict-resources",
                 "GPU"]) == 2
    assert "expected NAME=N" in capsys.readouterr().err
    # well-formed resources, an address no scheduler listens on: refused for the address, before any work
    assert main([*argv, "--predictor", "simulate", "--scheduler", "tcp://127.0.0.1:1", "--predict-resources",
                 "GPU=1"]) == 2
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:1" in capsys.readouterr().err
    assert main([*argv, "--predictor", "simulate", "--device", "cuda"]) == 2
    assert "--device applies to the histrackmap network" in capsys.readouterr().err
    assert not (tmp_path / "cache").exists()
