"""The demo path: the synthetic datasets as one cached artifact (keyed by seed and generator), then
the whole DAG on both of its datasets. A small DemoConfig keeps it to seconds."""

from __future__ import annotations

import json

import pytest

import data_specs.scene_report
from pipelines.cache import ArtifactStore, action_key
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages.demo_data import demo_datasets, run_demo_data
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import PredictConfig
from pipelines.stages.report import ReportConfig

demo = pytest.importorskip("histrackmap.synthetic.demo", reason="the demo data generator is not there yet")


def small_config(**changes):
    values = dict(nuscenes_train=1, nuscenes_val=2, nuscenes_keyframes=6, nuscenes_image_size=(96, 54), av2_train=1,
                  av2_val=1, av2_sweeps=24, av2_image_scale=0.05, world_grid=(3, 3))
    return demo.DemoConfig(**(values | changes))


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory):
    store = ArtifactStore(tmp_path_factory.mktemp("cache"))
    return store, run_demo_data(store, 0, small_config())


def test_demo_data_is_one_cached_artifact_per_seed(demo_store):
    store, ref = demo_store
    assert ref.executed
    again = run_demo_data(store, 0, small_config())
    assert not again.executed and again.key == ref.key
    datasets = {d.dataset: d for d in demo_datasets(ref, "val")}
    assert set(datasets) == {"nuscenes", "av2"} and {d.split for d in datasets.values()} == {"val"}
    assert (ref.file("data/demo.json")).is_file()
    assert all(p.startswith("data/") for p in ref.files)
    # the roots live inside the published artifact, not in its temporary folder
    assert datasets["av2"].root_path == ref.file("data/demo.json").parent / "av2"
    assert (datasets["av2"].root_path / "sensor" / "val" / ref.meta["scenes"]["av2"]["val"][0]).is_dir()
    with pytest.raises(ValueError, match="no split 'test'"):
        demo_datasets(ref, "test")


def test_seed_generator_version_and_sizes_enter_the_key(demo_store):
    store, ref = demo_store
    from pipelines.stages.demo_data import NAME, VERSION, DemoKey

    manifest = json.loads((store.artifact_dir(NAME, ref.key) / "manifest.json").read_text())
    assert manifest["config"]["seed"] == 0 and manifest["config"]["generator_version"] == demo.GENERATOR_VERSION
    assert manifest["config"]["config"]["nuscenes_val"] == 2
    base = DemoKey(seed=0, generator_version=demo.GENERATOR_VERSION, config=small_config())
    variants = [DemoKey(seed=1, generator_version=base.generator_version, config=base.config),
                DemoKey(seed=0, generator_version=base.generator_version + 1, config=base.config),
                DemoKey(seed=0, generator_version=base.generator_version, config=small_config(nuscenes_val=3))]
    tools = manifest["toolchain"]
    keys = {action_key(NAME, VERSION, key, {}, code=manifest["code"], toolchain=tools) for key in [base, *variants]}
    assert action_key(NAME, VERSION, base, {}, code=manifest["code"], toolchain=tools) == ref.key and len(keys) == 4


def test_whole_dag_on_both_demo_datasets(demo_store):
    store, ref = demo_store
    datasets = tuple(demo_datasets(ref, "val"))
    from histrackmap.predictors.simulate import noise_level
    from histrackmap.tracking import TrackerConfig

    plan = RunPlan(datasets=datasets,
                   predict=PredictConfig("simulate", simulate=noise_level(1, emit_track_ids=False),
                                         tracker=TrackerConfig()),
                   merge=MergeStageConfig(), evaluate=EvaluateConfig(),
                   report=ReportConfig("simulate", tuple((d.dataset, d.split) for d in datasets)))
    result = run_plan(plan, store, SyncExecutor(), progress=False, prior={"demo_data": ref})
    assert result.ok, [f.message for f in result.failures]
    assert result.executed_by_stage == {"demo_data": 1, "index": 2, "extract": 3, "gt_tracks": 3, "predict": 3, "merge": 3,
                                        "evaluate": 3, "render": 3, "report": 1}
    rows = data_specs.scene_report.validate(result.report.file("scene_report.parquet")).to_pylist()
    assert sorted((r["dataset"], r["scene_id"]) for r in rows) == sorted(
        [("nuscenes", s) for s in ref.meta["scenes"]["nuscenes"]["val"]] +
        [("av2", s) for s in ref.meta["scenes"]["av2"]["val"]])
    assert all(r["predictor"] == "simulate" and 0 < r["mAP"] <= 1 for r in rows)
    summary = json.loads(result.report.file("summary.json").read_text())
    assert set(summary["by_dataset"]) == {"nuscenes", "av2"}
    again = run_plan(plan, store, SyncExecutor(), progress=False, prior={"demo_data": run_demo_data(store, 0, small_config())})
    assert again.executed == 0
