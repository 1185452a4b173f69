"""City maps in the DAG on the two-scene straight road (a real nuScenes devkit dataroot): GT
replayed fuses to one element per GT element and scores 1, a warm rerun computes nothing, a later
scene adds one fold step, a bad scene fails its city with the scene named, and the outputs."""

from __future__ import annotations

import dataclasses
import sqlite3
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
import shapely.affinity

import data_specs.city_report
from histrackmap.city.gpkg import APPLICATION_ID, parse_blob
from histrackmap.merge.config import MergeConfig
from histrackmap.metrics import MetricsConfig
from histrackmap.predictors.simulate import SimulateConfig, noise_level
from histrackmap.tracking import TrackerConfig
from histrackmap.types import Roi
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.outputs import write_build_outputs
from pipelines.stages.city import city_stage_config
from pipelines.stages.common import DatasetRef
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import PredictConfig
from pipelines.stages.report import ReportConfig


def city_plan(root, *, simulate: SimulateConfig | None = None, scenes: tuple[str, ...] = ()) -> RunPlan:
    predict = PredictConfig("simulate", simulate=simulate or noise_level(0, emit_track_ids=True), tracker=TrackerConfig())
    return RunPlan(datasets=(DatasetRef("nuscenes", str(root), "mini_val"),), predict=predict,
                   merge=MergeStageConfig(merge=MergeConfig()), evaluate=EvaluateConfig(MetricsConfig()),
                   report=ReportConfig(predictor="simulate", splits=(("nuscenes", "mini_val"),)),
                   city=city_stage_config(Roi()), scenes=scenes)


def fold_steps(store: ArtifactStore) -> int:
    return len(list((store.root / "city_fold").glob("*/*/manifest.json")))


@pytest.fixture(scope="module")
def replayed(nuscenes_root, tmp_path_factory):
    store = ArtifactStore(tmp_path_factory.mktemp("cache"))
    first = run_plan(city_plan(nuscenes_root, scenes=("scene-0103",)), store, SyncExecutor(), progress=False)
    steps_after_one = fold_steps(store)
    result = run_plan(city_plan(nuscenes_root), store, SyncExecutor(), progress=False)
    return store, first, steps_after_one, result


def test_gt_replayed_fuses_to_one_element_per_gt_element_and_scores_one(replayed):
    _, _, _, result = replayed
    assert result.ok, result.failures
    assert len(result.cities) == 1
    rows = data_specs.city_report.validate(result.report.file("city_report.parquet")).to_pylist()
    assert len(rows) == 1 and rows[0]["n_scenes"] == 2 and rows[0]["error"] is None
    row = rows[0]
    for short in ("ped", "div", "bou"):
        assert row[f"n_pred_{short}"] == row[f"n_gt_{short}"], short
    assert row["GmAP"] == pytest.approx(1.0, abs=0.01)
    # the drives overlap on 11 m of the road (s 104..115): no element lies mostly there
    assert row["GmAP_drives_1"] == pytest.approx(1.0, abs=0.01) and row["GmAP_drives_2_3"] is None
    scene_rows = pq.read_table(result.report.file("scene_report.parquet")).to_pylist()
    assert all(r["GMN_mGAP"] is not None for r in scene_rows)


def test_scene_gmn_columns_score_globalmapnets_gt_map_cut_to_the_ego_pose_area(replayed, nuscenes_root):
    """GMN_* of a scene, recomputed here from its parts: the location's map built by GlobalMapNet's
    rules (nuscenes_gmn_map), cut by hand-built ego-pose boxes (yaw only), GAP of the merged map."""
    from data_specs.common import poses_to_numpy
    from histrackmap.city.gmn_gt import nuscenes_gmn_map
    from histrackmap.merge.geoparquet import to_shapely
    from histrackmap.metrics.gap import clip_gt, gap_records
    from histrackmap.types import MapClass
    from pipelines.stages import extract, merge
    from pipelines.stages.gmn_columns import gmn_columns

    _, _, _, result = replayed
    scene_rows = {r["scene_id"]: r for r in pq.read_table(result.report.file("scene_report.parquet")).to_pylist()}
    for s in result.scenes:
        frames = extract.read_frames(s.refs["extract"])
        gmn = nuscenes_gmn_map(nuscenes_root, s.scene.location)
        boxes = []
        for pose in poses_to_numpy(frames.column("ego2global")):
            yaw = np.arctan2(pose[1, 0], pose[0, 0])
            box = shapely.affinity.rotate(shapely.box(-30.0, -15.0, 30.0, 15.0), yaw, origin=(0, 0), use_radians=True)
            boxes.append(shapely.affinity.translate(box, pose[0, 3], pose[1, 3]))
        area = shapely.union_all(boxes)
        table = merge.read_global_map(s.refs["merge"])
        geoms, classes = to_shapely(table), table.column("class_id").to_numpy()
        scores = table.column("score").to_numpy().astype(float)
        parts = []
        for c in MapClass:
            rows = np.flatnonzero(classes == int(c))
            preds = [shapely.get_coordinates(geoms[r].exterior if c == MapClass.PED_CROSSING else geoms[r]) for r in rows]
            parts.append(gap_records(preds, scores[rows], clip_gt(gmn.of_class(int(c)), area), (0.5, 1.0, 1.5)))
        expected = gmn_columns(parts)
        assert expected["GMN_mGAP"] is not None
        for key, value in expected.items():
            assert scene_rows[s.scene.scene_id][key] == pytest.approx(value, abs=1e-9), (s.scene.scene_id, key)


def test_a_later_scene_adds_one_fold_step_and_a_warm_rerun_computes_nothing(replayed, nuscenes_root):
    store, first, steps_after_one, result = replayed
    assert steps_after_one == 1 and fold_steps(store) == 2  # scene-0916 (later) folded onto scene-0103's step
    assert first.executed_by_stage["city"] == 1 and result.executed_by_stage["city"] == 1
    # the fold steps are counted with the run's stages, and the city names them: 1 computed, 1 from the store
    assert first.executed_by_stage["city_fold"] == 1 and result.executed_by_stage["city_fold"] == 1
    (city,) = result.cities.values()
    assert city.fold_counts() == {"computed": 1, "cached": 1} and len(city.folds) == 2
    assert [f.meta["scene_id"] for f in city.folds] == ["scene-0103", "scene-0916"]
    again = run_plan(city_plan(nuscenes_root), store, SyncExecutor(), progress=False)
    assert again.executed == 0 and again.executed_by_stage == {}
    assert again.cities == result.cities
    (city,) = again.cities.values()
    assert city.fold_counts() == {"computed": 0, "cached": 2}


def test_run_json_and_log_name_the_fold_steps(replayed, tmp_path, caplog):
    import json
    import logging

    from pipelines.cli.common import finish
    from pipelines.progress import describe_folds

    _, _, _, result = replayed
    write_build_outputs(result, tmp_path / "out", command="test")
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    (name,) = run["artifacts"]["cities"]
    assert [len(k) for k in run["artifacts"]["city_folds"][name]] == [64, 64]
    assert run["executed_by_stage"]["city_fold"] == 1
    assert (run["n_scenes"], run["n_failed"], run["n_cities"], run["n_cities_failed"]) == (2, 0, 1, 0)
    (city,) = result.cities.values()
    assert describe_folds(city) == "; fold steps: 1 computed, 1 cached"
    with caplog.at_level(logging.INFO, logger="pipelines"):
        finish(result, tmp_path / "out" / "run.json")
    assert "2 scene(s) done, 0 failed; 1 city map(s) done, 0 failed; " in caplog.text


def test_outputs_geoparquet_geopackage_png(replayed, tmp_path):
    _, _, _, result = replayed
    out = tmp_path / "out"
    write_build_outputs(result, out, command="test")
    (dataset, location), ref = next(iter(result.cities.items()))
    stem = out / "city_maps" / f"{dataset}-{location}"
    table = pq.read_table(f"{stem}.parquet")
    assert table.num_rows > 0 and b"geo" in table.schema.metadata
    assert Path(f"{stem}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with sqlite3.connect(f"{stem}.gpkg") as db:
        assert db.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
        layers = {r[0] for r in db.execute("SELECT table_name FROM gpkg_contents")}
        assert layers == {"city_map", "city_gt", "scene_areas"}
        blobs = db.execute("SELECT element_id, geom FROM city_map ORDER BY element_id").fetchall()
    parquet = dict(zip(table.column("element_id").to_pylist(), shapely.from_wkb(table.column("geometry").to_pylist())))
    assert len(blobs) == table.num_rows
    for element_id, blob in blobs:
        srs, geometry = parse_blob(blob)
        assert srs != 4326 and shapely.equals_exact(geometry, parquet[element_id], 1e-9)
    report = pq.read_table(out / "city_report.parquet")
    assert report.column("seconds")[0].as_py() > 0  # filled from the manifest in the published copy


def test_a_scene_with_an_empty_map_fails_its_city_naming_the_scene(nuscenes_root, tmp_path, caplog):
    import json
    import logging

    from pipelines.cli.common import finish

    store = ArtifactStore(tmp_path / "cache")
    blind = dataclasses.replace(noise_level(0, emit_track_ids=True), drop_prob=1.0)
    result = run_plan(city_plan(nuscenes_root, simulate=blind), store, SyncExecutor(), progress=False)
    assert all(s.failure is None for s in result.scenes)  # the scenes themselves are fine
    assert result.cities == {}
    [failure] = [f for f in result.failures if f.stage == "city"]
    assert "scene scene-0103: global_map is empty" in failure.message
    rows = pq.read_table(result.report.file("city_report.parquet")).to_pylist()
    assert rows[0]["error"].startswith("city: CityError: scene scene-0103") and rows[0]["GmAP"] is None
    assert fold_steps(store) == 0  # nothing published for the city
    out = tmp_path / "out"
    write_build_outputs(result, out, command="test")
    run = json.loads((out / "run.json").read_text())
    assert not (out / "city_maps").exists()
    # counted apart: both scenes are done, the city failed (it was counted as a third failed scene)
    assert (run["n_scenes"], run["n_failed"], run["n_cities"], run["n_cities_failed"]) == (2, 0, 1, 1)
    with caplog.at_level(logging.INFO, logger="pipelines"):
        finish(result, out / "run.json")
    assert "2 scene(s) done, 0 failed; 0 city map(s) done, 1 failed; " in caplog.text


def test_the_next_run_scores_from_the_kept_inputs_and_gets_what_a_cold_score_gets(replayed, nuscenes_root, tmp_path):
    from histrackmap.city.score_table import INPUT_FILES
    from pipelines.stages.city import kept_score_inputs

    store, first, _, result = replayed
    (city,) = result.cities.values()
    assert all(name in city.files for name in INPUT_FILES)
    plan = city_plan(nuscenes_root)
    kept = kept_score_inputs(store, city.folds[:1], plan.city, ())  # what the first run (scene-0103) scored
    assert kept is not None and [k.split(":")[0] for k in kept._scenes] == ["scene-0103"]
    assert kept_score_inputs(store, (), plan.city, ()) is None
    cold = run_plan(plan, ArtifactStore(tmp_path / "cold"), SyncExecutor(), progress=False)
    (cold_city,) = cold.cities.values()
    assert (cold_city.key, cold_city.digest) == (city.key, city.digest)  # the kept inputs change nothing
