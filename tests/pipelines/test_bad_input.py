"""Bad dataset input: the damaged scene fails with a clear error, the other scenes are extracted,
the run exits non-zero with the error in run.json. Uses copies of the shared AV2 log."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest

import data_specs.frames
from pipelines.cache import ArtifactStore
from pipelines.cli import main
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages.common import DatasetRef

GOOD = "11111111-0000-4000-8000-000000000001"
BAD = "22222222-0000-4000-8000-000000000002"


def _map_file(log):
    (path,) = (log / "map").glob("log_map_archive_*.json")
    return path


def _edit_poses(log, edit):
    path = log / "city_SE3_egovehicle.feather"
    table = feather.read_table(path)
    feather.write_feather(edit(table), path)
    return path


def _nan_pose(table: pa.Table) -> pa.Table:
    ts = table.column("timestamp_ns").to_numpy()
    tx = table.column("tx_m").to_numpy().copy()
    tx[np.flatnonzero(ts % 1000 == 0)[8]] = np.nan  # the LiDAR sweep of the 3rd keyframe
    return table.set_column(table.schema.get_field_index("tx_m"), "tx_m", pa.array(tx))


def _no_keyframes(table: pa.Table) -> pa.Table:
    ts = table.column("timestamp_ns").to_numpy()
    return table.set_column(table.schema.get_field_index("timestamp_ns"), "timestamp_ns", pa.array(ts + 1))


DAMAGES = {
    # name: (damage the log, file named in the error, words of the error)
    "missing_map_file": (lambda log: _map_file(log).unlink(), "map", "no vector map file"),
    "truncated_json": (lambda log: _map_file(log).write_bytes(_map_file(log).read_bytes()[:50_000]),
                       "log_map_archive_", "truncated"),
    "nan_pose": (lambda log: _edit_poses(log, _nan_pose), "city_SE3_egovehicle.feather", "non-finite pose"),
    "no_keyframes": (lambda log: _edit_poses(log, _no_keyframes), BAD, "no keyframes"),
}


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")  # the good log is extracted once for all damages


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_damaged_scene_fails_alone(av2_log_copy, tmp_path, shared_cache, capsys, damage):
    root = tmp_path / "av2"
    av2_log_copy(root, GOOD)
    bad_log = av2_log_copy(root, BAD)
    apply, named_file, words = DAMAGES[damage]
    apply(bad_log)
    out = tmp_path / "out"
    rc = main(["extract", "--dataset", "av2", "--dataroot", str(root), "--split", "val", "--out", str(out),
               "--cache", str(shared_cache), "--scheduler", "sync", "--no-progress"])
    assert rc == 1
    run = json.loads((out / "run.json").read_text())
    assert run["n_scenes"] == 2 and run["n_failed"] == 1
    (failure,) = run["failures"]
    assert failure["scene_id"] == BAD and failure["stage"] == "extract"
    assert failure["message"].startswith("DatasetError: ")
    assert named_file in failure["message"] and f"scene {BAD}" in failure["message"] and words in failure["message"]
    # the good log is complete, the bad one has no output folder
    frames = data_specs.frames.validate(out / GOOD / "frames.parquet")
    assert frames.num_rows == 40
    assert (out / GOOD / "gt_instances.parquet").is_file()
    assert not (out / BAD).exists()
    by_scene = {s["scene_id"]: s for s in run["artifacts"]["scenes"]}
    assert "error" in by_scene[BAD] and "error" not in by_scene[GOOD]
    assert "extract" in by_scene[GOOD]["keys"] and "extract" not in by_scene[BAD]["keys"]
    err = capsys.readouterr().err
    assert f"av2/{BAD} extract: FAILED" in err and words in err


def test_changing_one_log_file_reruns_only_that_log(av2_log_copy, tmp_path):
    root = tmp_path / "av2"
    av2_log_copy(root, GOOD)
    other = av2_log_copy(root, BAD)
    store = ArtifactStore(tmp_path / "cache")
    plan = RunPlan(datasets=(DatasetRef("av2", str(root), "val"),))
    first = run_plan(plan, store, SyncExecutor(), progress=False)
    assert first.ok and first.executed == 1 + 2 * len(plan.scene_stages)
    _edit_poses(other, lambda t: t.slice(0, t.num_rows - 50))  # that log now ends 5 s earlier
    second = run_plan(plan, store, SyncExecutor(), progress=False)
    assert second.ok
    assert second.executed_by_stage == {"index": 1, "extract": 1} | (
        {"gt_tracks": 1} if "gt_tracks" in plan.scene_stages else {})
    keys = {s.scene.scene_id: s.refs["extract"].key for s in second.scenes}
    assert keys[GOOD] == {s.scene.scene_id: s.refs["extract"].key for s in first.scenes}[GOOD]
    assert {s.scene.scene_id: s.scene.n_frames for s in second.scenes}[BAD] < 40
    assert run_plan(plan, store, SyncExecutor(), progress=False).executed == 0


def test_unknown_dataset_split_and_missing_root_are_clear_errors(tmp_path, capsys):
    rc = main(["extract", "--dataset", "av2", "--dataroot", str(tmp_path), "--split", "valid", "--out",
               str(tmp_path / "o"), "--scheduler", "sync"])
    assert rc == 2 and "unknown av2 split 'valid'" in capsys.readouterr().err
    rc = main(["extract", "--dataset", "av2", "--dataroot", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
               "--scheduler", "sync"])
    assert rc == 2 and "missing: no such folder" in capsys.readouterr().err
    rc = main(["extract", "--dataset", "av2", "--dataroot", str(tmp_path), "--out", str(tmp_path / "o"),
               "--cache", str(tmp_path / "cache"), "--scheduler", "sync"])  # a folder without sensor/val
    err = capsys.readouterr().err
    assert rc == 2 and "no AV2 split folder" in err and str(tmp_path / "sensor" / "val") in err


def test_map_repairs_reach_summary_json_and_run_json(av2_log_copy, tmp_path):
    """One drivable area of the shared log made self-intersecting: MapTracker drops it, which the
    extractor counts (tests/datasets/test_validate.py); the count reaches the run's outputs."""
    from histrackmap.datasets.validate import AV2_DRIVABLE_AREA_DROPPED

    root = tmp_path / "av2"
    map_file = _map_file(av2_log_copy(root, GOOD))
    data = json.loads(map_file.read_text())
    points = data["drivable_areas"]["1413643"]["area_boundary"]  # vertices 1 and 2 swapped: a bow tie
    points[1], points[2] = points[2], points[1]
    map_file.write_text(json.dumps(data))
    out = tmp_path / "out"
    assert main(["build-global-maps", "--dataset", "av2", "--dataroot", str(root), "--split", "val", "--predictor",
                 "simulate", "--out", str(out), "--cache", str(tmp_path / "cache"), "--scheduler", "sync",
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["map_repairs"] == {"total": {AV2_DRIVABLE_AREA_DROPPED: 1},
                                      "scenes": [{"dataset": "av2", "scene_id": GOOD,
                                                  "repairs": {AV2_DRIVABLE_AREA_DROPPED: 1}}]}
    (scene,) = json.loads((out / "run.json").read_text())["artifacts"]["scenes"]
    assert scene["scene_id"] == GOOD and scene["map_repairs"] == {AV2_DRIVABLE_AREA_DROPPED: 1}
