"""The extract DAG (index -> extract -> gt_tracks) on real datasets: caching, re-runs, schedulers."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging

import pyarrow.parquet as pq
import pytest

import data_specs.frames
import data_specs.gt_instances
from histrackmap.datasets.base import ExtractConfig
from histrackmap.types import Roi
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor, open_executor
from pipelines.stages.common import DatasetRef

HAVE_TRACK_IDS = importlib.util.find_spec("histrackmap.metrics.track_ids") is not None
needs_track_ids = pytest.mark.skipif(not HAVE_TRACK_IDS, reason="histrackmap.metrics.track_ids is not there yet")
SCENES = ("scene-0103", "scene-0916")


def nuscenes_plan(root, **changes) -> RunPlan:
    plan = RunPlan(datasets=(DatasetRef("nuscenes", str(root), "mini_val"),), track_gt=HAVE_TRACK_IDS)
    return dataclasses.replace(plan, **changes)


def keys(result) -> dict:
    return {(s.scene.scene_id, stage): (ref.key, ref.digest) for s in result.scenes for stage, ref in s.refs.items()}


def test_second_run_executes_no_stage(nuscenes_root, tmp_path):
    store = ArtifactStore(tmp_path / "cache")
    plan = nuscenes_plan(nuscenes_root)
    first = run_plan(plan, store, SyncExecutor(), progress=False)
    assert first.ok, first.failures
    assert [s.scene.scene_id for s in first.scenes] == list(SCENES)
    per_scene = len(plan.scene_stages)
    assert first.executed == 1 + 2 * per_scene
    assert first.executed_by_stage == {"index": 1, "extract": 2} | ({"gt_tracks": 2} if HAVE_TRACK_IDS else {})
    second = run_plan(plan, store, SyncExecutor(), progress=False)
    assert second.executed == 0 and second.executed_by_stage == {}
    assert keys(second) == keys(first)
    extracted = first.scenes[0].refs["extract"]
    frames = data_specs.frames.validate(extracted.file("frames.parquet"))
    assert frames.num_rows == 6 and extracted.meta["n_frames"] == 6
    data_specs.gt_instances.validate(extracted.file("gt_instances.parquet"))


@needs_track_ids
def test_changing_one_config_value_reruns_exactly_the_stages_downstream(nuscenes_root, tmp_path):
    """The run's ROI (one per run: extract's, which gt_tracks takes; the index lists the scenes for
    the extract config) reruns index, extract and gt_tracks."""
    store = ArtifactStore(tmp_path / "cache")
    plan = nuscenes_plan(nuscenes_root)
    first = run_plan(plan, store, SyncExecutor(), progress=False)
    changed = run_plan(nuscenes_plan(nuscenes_root, extract=ExtractConfig(roi=Roi(100.0, 50.0))), store,
                       SyncExecutor(), progress=False)
    assert changed.ok and changed.executed_by_stage == {"index": 1, "extract": 2, "gt_tracks": 2}
    for before, after in zip(first.scenes, changed.scenes):
        assert after.refs["extract"].key != before.refs["extract"].key
        assert after.refs["gt_tracks"].key != before.refs["gt_tracks"].key
    # and back: both variants are in the store now
    assert run_plan(plan, store, SyncExecutor(), progress=False).executed == 0


def test_force_recomputes_the_stage_and_what_depends_on_it(nuscenes_root, tmp_path):
    store = ArtifactStore(tmp_path / "cache")
    plan = nuscenes_plan(nuscenes_root)
    first = run_plan(plan, store, SyncExecutor(), progress=False)
    forced = run_plan(nuscenes_plan(nuscenes_root, force=frozenset({"extract"})), store, SyncExecutor(), progress=False)
    assert forced.executed_by_stage == {"extract": 2} | ({"gt_tracks": 2} if HAVE_TRACK_IDS else {})
    assert keys(forced) == keys(first)  # same inputs, same bytes
    with pytest.raises(ValueError, match="unknown stage"):
        nuscenes_plan(nuscenes_root, force=frozenset({"extrct"}))


def test_corrupted_stage_output_is_rebuilt_and_nothing_else(nuscenes_root, tmp_path, caplog):
    store = ArtifactStore(tmp_path / "cache")
    plan = nuscenes_plan(nuscenes_root)
    first = run_plan(plan, store, SyncExecutor(), progress=False)
    frames_file = first.scenes[1].refs["extract"].file("frames.parquet")
    frames_file.write_bytes(frames_file.read_bytes()[:-100])  # a truncated Parquet file
    with caplog.at_level(logging.WARNING):
        second = run_plan(plan, store, SyncExecutor(), progress=False)
    assert second.ok and second.executed_by_stage == {"extract": 1}  # same bytes again: gt_tracks is a hit
    assert second.scenes[1].refs["extract"].event.startswith("rebuilt")
    assert keys(second) == keys(first)
    assert any("scene-0916 extract: rebuilt" in r.getMessage() and "frames.parquet" in r.getMessage()
               for r in caplog.records if r.name == "pipelines.progress")
    data_specs.frames.validate(frames_file)


def test_scene_selection_and_unknown_scene(nuscenes_root, tmp_path):
    store = ArtifactStore(tmp_path / "cache")
    only = run_plan(nuscenes_plan(nuscenes_root, scenes=("scene-0916",)), store, SyncExecutor(), progress=False)
    assert [s.scene.scene_id for s in only.scenes] == ["scene-0916"]
    with pytest.raises(ValueError, match="unknown scene id.*scene-9999.*known: scene-0103, scene-0916"):
        run_plan(nuscenes_plan(nuscenes_root, scenes=("scene-9999",)), store, SyncExecutor(), progress=False)


def test_local_cluster_and_sync_give_the_same_artifacts(nuscenes_root, tmp_path, dask_client, caplog, capsys):
    plan = nuscenes_plan(nuscenes_root)
    sync = run_plan(plan, ArtifactStore(tmp_path / "sync"), SyncExecutor(), progress=False)
    with open_executor(dask_client) as executor:
        assert executor.description.startswith("dask.distributed at tcp://")
        with caplog.at_level(logging.INFO, logger="pipelines.progress"):
            distributed = run_plan(plan, ArtifactStore(tmp_path / "cluster"), executor, progress=True)
        again = run_plan(plan, ArtifactStore(tmp_path / "cluster"), executor, progress=False)
    # one progress line per finished (scene, stage), with its timing; stderr is no terminal here: no bar,
    # a line per finished scene instead
    lines = [r.getMessage() for r in caplog.records if r.name == "pipelines.progress"]
    stage_lines = [line for line in lines if not line.startswith("[")]
    assert len(stage_lines) == 2 * len(plan.scene_stages)
    assert all(" computed " in line and line.endswith(" s") for line in stage_lines)
    scene_lines = sorted(line for line in lines if line.startswith("["))
    assert [line.split(" ", 1)[0] for line in scene_lines] == ["[1/2]", "[2/2]"]
    assert sorted(line.split(" ")[1] for line in scene_lines) == [f"nuscenes/{scene}" for scene in SCENES]
    assert all(" done in " in line and line.endswith(" s") for line in scene_lines)
    assert "\r" not in capsys.readouterr().err
    assert sync.ok and distributed.ok
    assert keys(distributed) == keys(sync) and len(keys(sync)) == 2 * len(plan.scene_stages)
    assert distributed.executed == sync.executed == 1 + 2 * len(plan.scene_stages)
    assert again.executed == 0
    # the tasks ran in the worker processes, not here
    workers = dask_client.scheduler_info()["workers"]
    assert len(workers) == 2
    for scene in distributed.scenes:
        manifest = json.loads((tmp_path / "cluster" / "extract" / scene.refs["extract"].key[:2] /
                               scene.refs["extract"].key / "manifest.json").read_text())
        assert manifest["pid"] != __import__("os").getpid()


def test_cli_extract_writes_scene_folders_and_run_json(nuscenes_root, tmp_path, capsys):
    from pipelines.cli import main

    argv = ["extract", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
            "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache"), "--scheduler", "sync"]
    if not HAVE_TRACK_IDS:
        argv.append("--no-track-ids")
    assert main(argv) == 0
    for scene in SCENES:
        folder = tmp_path / "out" / scene
        frames = data_specs.frames.validate(folder / "frames.parquet")
        gt = data_specs.gt_instances.validate(folder / "gt_instances.parquet")
        assert set(frames.column("scene_id").to_pylist()) == {scene} and gt.num_rows > 0
        if HAVE_TRACK_IDS:
            assert gt.column("gt_track_id").null_count == 0
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["executed"] == 1 + 2 * len(run["stages"]) and run["n_failed"] == 0
    assert [s["scene_id"] for s in run["artifacts"]["scenes"]] == list(SCENES)
    extract_key = run["artifacts"]["scenes"][0]["keys"]["extract"]
    cached = tmp_path / "cache" / "extract" / extract_key[:2] / extract_key / "frames.parquet"
    assert pq.read_table(cached).equals(pq.read_table(tmp_path / "out" / SCENES[0] / "frames.parquet"))
    assert main(argv) == 0
    assert json.loads((tmp_path / "out" / "run.json").read_text())["executed"] == 0
    err = capsys.readouterr().err
    assert "scene-0103 extract: computed" in err and "scene-0103 extract: cached" in err


@pytest.mark.parametrize("argv, message", [
    (["--dataset", "nuscenes", "--split", "val_typo"], "unknown nuscenes split 'val_typo'"),
    (["--dataset", "nuscenes", "--dataroot", "/no/such/folder"], "--dataroot /no/such/folder: no such folder"),
])
def test_cli_bad_split_or_dataroot_is_a_clear_error(nuscenes_root, tmp_path, capsys, argv, message):
    from pipelines.cli import main

    base = ["extract", "--dataroot", str(nuscenes_root), "--out", str(tmp_path / "out"),
            "--cache", str(tmp_path / "cache"), "--scheduler", "sync"]
    assert main(base + argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_unknown_dataset_is_refused_by_argparse(tmp_path, capsys):
    from pipelines.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["extract", "--dataset", "kitti", "--dataroot", str(tmp_path), "--out", str(tmp_path / "o")])
    assert exit_info.value.code == 2
    assert "invalid choice: 'kitti'" in capsys.readouterr().err


def test_every_command_has_help(capsys):
    from pipelines.cli import main

    for command in ("extract", "build-global-maps", "demo-data"):
        with pytest.raises(SystemExit) as exit_info:
            main([command, "--help"])
        assert exit_info.value.code == 0
        text = capsys.readouterr().out
        assert "--cache" in text
        if command != "demo-data":  # the exit codes and the no-worker deadline of the runs
            assert "exit status:" in text and "--timeout SECONDS" in text
            for code, words in (("0", "every scene"), ("1", "a scene (or the report) failed"), ("2", "bad arguments"),
                                ("3", "could not write the outputs"), ("4", "no Dask worker")):
                assert f"  {code}  " in text and words in text
    with pytest.raises(SystemExit) as exit_info:
        main(["extract", "--dataset", "av2", "--dataroot", ".", "--out", "o", "--timeout", "-1"])
    assert exit_info.value.code == 2 and "finite number of seconds >= 0" in capsys.readouterr().err


def test_cli_runs_on_an_existing_cluster_by_address_or_environment(nuscenes_root, tmp_path, dask_client, monkeypatch):
    from pipelines.cli import main

    address = dask_client.scheduler.address
    base = ["extract", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
            "--cache", str(tmp_path / "cache"), "--no-progress"]
    assert main(base + ["--out", str(tmp_path / "a"), "--scheduler", address]) == 0
    run = json.loads((tmp_path / "a" / "run.json").read_text())
    assert run["scheduler"] == f"dask.distributed at {address}" and run["n_failed"] == 0
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", address)
    assert main(base + ["--out", str(tmp_path / "b")]) == 0
    run = json.loads((tmp_path / "b" / "run.json").read_text())
    assert run["scheduler"] == f"dask.distributed at {address}" and run["executed"] == 0


def test_cli_malformed_scheduler_is_a_clear_error(nuscenes_root, tmp_path, capsys):
    from pipelines.cli import main

    rc = main(["extract", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
               "--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c"), "--scheduler", "localhost8786"])
    assert rc == 2 and "expected 'sync', 'local' or a scheduler address like tcp://host:8786" in capsys.readouterr().err


def test_workers_import_the_run_modules_before_any_task(nuscenes_root, dask_client):
    """Two threads of a worker (the task's and the one unpickling the next task) must never import
    one module at once: every module a task may import is loaded when the run starts."""
    from pipelines.dag import run_modules

    plan = nuscenes_plan(nuscenes_root)
    modules = run_modules(plan)
    assert {"pipelines.dag", "histrackmap.metrics.track_ids", "histrackmap.datasets.nuscenes"} <= set(modules)
    with open_executor(dask_client) as executor:
        executor.prepare(modules)
    loaded = dask_client.run(lambda: sorted(set(__import__("sys").modules) & {"scipy.spatial.distance",
                                                                                "nuscenes.nuscenes"}))
    assert list(loaded.values()) == [["nuscenes.nuscenes", "scipy.spatial.distance"]] * 2


def test_local_cluster_leaves_port_8787_alone(recwarn):
    """No dashboard is asked for: a cluster already on 8787 must not make ours warn about it."""
    import socket

    import distributed

    from pipelines.executor import local_cluster

    with socket.socket() as busy:
        try:
            busy.bind(("127.0.0.1", 8787))
        except OSError:
            pass  # already taken by someone else: the same situation
        with local_cluster(1) as cluster, distributed.Client(cluster) as client:
            assert client.scheduler_info()["services"]["dashboard"] != 8787
    assert not [w for w in recwarn if "8787" in str(w.message)]


class Recording:
    """An executor that passes everything to a real one and records which keys reached it."""

    def __init__(self, inner):  # noqa: ANN001
        self.inner, self.description, self.sent = inner, inner.description, []

    def call(self, fn, *args):  # noqa: ANN001, ANN201
        return self.inner.call(fn, *args)

    def run_graph(self, graph, keys, on_done):  # noqa: ANN001, ANN201
        self.sent.append(list(keys))
        return self.inner.run_graph(graph, keys, on_done)

    def __getattr__(self, name):  # noqa: ANN001, ANN204 - prepare, ... of the real executor
        return getattr(self.inner, name)


@needs_track_ids
def test_cached_tasks_are_resolved_here_and_only_the_rest_goes_to_the_cluster(nuscenes_root, tmp_path, dask_client):
    store = ArtifactStore(tmp_path / "cache")
    plan = nuscenes_plan(nuscenes_root)
    with open_executor(dask_client) as executor:
        first = run_plan(plan, store, Recording(executor), progress=False)
        rerun = Recording(executor)
        again = run_plan(plan, store, rerun, progress=False)
        assert again.executed == 0 and rerun.sent == []  # nothing to do: no task reached a worker
        assert keys(again) == keys(first)
        changed_plan = nuscenes_plan(nuscenes_root, force=frozenset({"gt_tracks"}))  # gt_tracks alone recomputed
        changed = Recording(executor)
        result = run_plan(changed_plan, store, changed, progress=False)
    assert result.ok and result.executed_by_stage == {"gt_tracks": 2}
    # the cached extracts were looked up here and handed to the cluster as values
    assert [[key.rsplit("|", 1)[0] for key in keys] for keys in changed.sent] == [
        [f"gt_tracks|nuscenes|{scene}" for scene in SCENES]]  # then `|<run id>`
    for before, after in zip(first.scenes, result.scenes):
        assert after.refs["extract"] == before.refs["extract"]
        manifest = json.loads((store.root / "gt_tracks" / after.refs["gt_tracks"].key[:2] /
                               after.refs["gt_tracks"].key / "manifest.json").read_text())
        assert manifest["pid"] != __import__("os").getpid()  # computed on a worker


def test_forcing_the_checkpoint_recomputes_what_forcing_its_predictions_does() -> None:
    from pipelines.registry import forced_closure

    # the city stages read the scenes' merged maps (gap: per scene; city_fold, city: per location)
    assert forced_closure({"train"}) == {"train", "predict", "merge", "evaluate", "render", "report", "gap",
                                         "city_fold", "city"}
    assert forced_closure({"train"}) - {"train"} == forced_closure({"predict"})
