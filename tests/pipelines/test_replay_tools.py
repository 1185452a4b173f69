"""Replay end to end on a generated nuScenes dataroot (two scenes on a road at 30 deg, one driven
backwards): ground truth written as each tool writes it scores what the tool's own evaluator
gives; a noisy MapTracker file scores in the pipeline what the metrics CLI gives on the same
predictions; missing frames are counted in the report, a file without a scene's frames fails it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

import data_specs.scene_report
from data_specs.common import write_table
from histrackmap.merge.config import MergeConfig
from histrackmap.metrics import MetricsConfig
from histrackmap.metrics.__main__ import main as metrics_main
from histrackmap.predictors.replay_writers import write_maptr_json, write_pos_predictions, write_submission_json
from histrackmap.predictors.simulate import noise_level, simulate_scene
from histrackmap.predictors.tables import predictions_table
from histrackmap.tracking import TrackerConfig
from histrackmap.types import Roi
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages import extract, gt_tracks
from pipelines.stages.common import DatasetRef
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import FileRef, PredictConfig
from pipelines.stages.render import RenderConfig
from pipelines.stages.report import ReportConfig

ROI = Roi()
SCENES = ("scene-0103", "scene-0916")


def plan(root: Path, predict: PredictConfig | None = None, note: str = "") -> RunPlan:
    dataset = (DatasetRef("nuscenes", str(root), "mini_val"),)
    if predict is None:
        return RunPlan(datasets=dataset)
    return RunPlan(datasets=dataset, predict=predict, merge=MergeStageConfig(merge=MergeConfig()),
                   render=RenderConfig(png=False),
                   evaluate=EvaluateConfig(MetricsConfig(roi=ROI, cmap_derive_track_ids="never")),  # as the CLI
                   report=ReportConfig(predictor="replay", splits=(("nuscenes", "mini_val"),), note=note))


@pytest.fixture(scope="module")
def scenes(nuscenes_root, tmp_path_factory):
    """The store, and the frames and GT (with track ids) of both scenes."""
    store = ArtifactStore(tmp_path_factory.mktemp("cache"))
    result = run_plan(plan(nuscenes_root), store, SyncExecutor(), progress=False)
    assert result.ok, result.failures
    frames = pa.concat_tables([extract.read_frames(s.refs["extract"]) for s in result.scenes])
    gt = pa.concat_tables([gt_tracks.read_gt(s.refs["gt_tracks"]) for s in result.scenes])
    return store, frames, gt


def gt_as_predictions(gt: pa.Table, scores: np.ndarray, *, with_ids: bool = False) -> pa.Table:
    tables = []
    for scene in SCENES:
        rows = pc.equal(gt.column("scene_id"), scene).to_numpy(zero_copy_only=False)
        part = gt.filter(pa.array(rows))
        tables.append(predictions_table(
            "nuscenes", scene, part.column("frame_index").to_numpy(), part.column("class_id").to_numpy(),
            scores[rows], [np.asarray(p) for p in part.column("points").to_pylist()],
            part.column("gt_track_id").to_pylist() if with_ids else None))
    return pa.concat_tables(tables)


def noise_queries(frames: pa.Table, per_frame: int, rng: np.random.Generator) -> pa.Table:
    """What a network's unused queries look like: short random lines, scores under 0.4."""
    tables = []
    for scene in SCENES:
        n_frames = int(pc.sum(pc.equal(frames.column("scene_id"), scene)).as_py())
        count = n_frames * per_frame
        starts = rng.uniform([-30, -15], [30, 15], size=(count, 2))
        lines = [np.linspace(s, s + rng.uniform(-4, 4, 2), 20) for s in starts]
        tables.append(predictions_table("nuscenes", scene, np.repeat(np.arange(n_frames), per_frame),
                                        rng.integers(0, 3, count), rng.uniform(0.0, 0.39, count), lines))
    return pa.concat_tables(tables)


def run_replay(store, root, path: Path, *, tracker: str | None = None, trust_pickle: bool = False, note: str = ""):
    predict = PredictConfig("replay", predictions=FileRef.of(path), trust_pickle=trust_pickle, track_ids=tracker,
                            tracker=TrackerConfig(), roi=ROI)
    return run_plan(plan(root, predict, note), store, SyncExecutor(), progress=False)


def report(result) -> tuple[list[dict], dict]:
    rows = data_specs.scene_report.validate(result.report.file("scene_report.parquet")).to_pylist()
    return rows, json.loads(result.report.file("summary.json").read_text())


def assert_scores(result, cmap: float = 1.0, gmap_min: float = 0.99) -> None:
    assert result.ok, result.failures
    rows, summary = report(result)
    assert [r["scene_id"] for r in rows] == list(SCENES)
    for row in rows:
        assert row["mAP"] == pytest.approx(1.0), row
        assert row["CmAP"] == pytest.approx(cmap), row
        assert row["GmAP"] >= gmap_min, row
        assert row["n_frames_missing"] == 0 and row["n_pred_skipped"] == 0
    assert summary["pooled"]["map"]["mean"] == pytest.approx(1.0)


def test_maptracker_every_query_file_of_gt_scores_one_with_maptrackers_ids_and_ours(scenes, nuscenes_root, tmp_path):
    store, frames, gt = scenes
    rng = np.random.default_rng(0)
    every_query = pa.concat_tables([gt_as_predictions(gt, rng.uniform(0.6, 1.0, gt.num_rows)),
                                    noise_queries(frames, 60, rng)])
    path = write_submission_json(every_query, frames, tmp_path / "submission_vector.json", roi=ROI,
                                 with_track_ids=False)
    result = run_replay(store, nuscenes_root, path)
    assert_scores(result)
    for scene in result.scenes:
        meta = scene.refs["predict"].meta
        assert meta["track_ids"] == "maptracker" and meta["source_format"] == "submission_vector"
        assert meta["n_predictions"] > 60 * scene.scene.n_frames  # every query is kept (mAP ranks them all)
    history = run_replay(store, nuscenes_root, path, tracker="history-map")  # ours, on the rows it may track
    assert_scores(history)
    assert {s.refs["predict"].meta["track_ids"] for s in history.scenes} == {"history-map"}


def test_gt_scored_under_0_4_keeps_map_one_and_maptrackers_cmap_zero(scenes, nuscenes_root, tmp_path):
    # MapTracker's evaluator ranks every vector: mAP 1. Its C-mAP tools track score > 0.4 only: none.
    store, frames, gt = scenes
    low = gt_as_predictions(gt, np.random.default_rng(1).uniform(0.10, 0.39, gt.num_rows))
    result = run_replay(store, nuscenes_root, write_submission_json(low, frames, tmp_path / "s.json", roi=ROI,
                                                                    with_track_ids=False))
    assert result.ok, result.failures
    for row in report(result)[0]:
        assert row["mAP"] == pytest.approx(1.0) and row["CmAP"] == 0.0


def test_maptr_lidar_frame_file_and_maptracker_pickle_of_gt_score_one(scenes, nuscenes_root, tmp_path):
    store, frames, gt = scenes
    scores = np.random.default_rng(2).uniform(0.5, 1.0, gt.num_rows)
    maptr = write_maptr_json(gt_as_predictions(gt, scores), frames, tmp_path / "nuscmap_results.json")
    result = run_replay(store, nuscenes_root, maptr)
    assert_scores(result)
    assert {s.refs["predict"].meta["source_format"] for s in result.scenes} == {"maptr"}
    pickle_path = write_pos_predictions(gt_as_predictions(gt, scores, with_ids=True), frames,
                                        tmp_path / "pos_predictions.pkl", roi=ROI)
    tracked = run_replay(store, nuscenes_root, pickle_path, trust_pickle=True)
    assert_scores(tracked)
    assert {s.refs["predict"].meta["track_ids"] for s in tracked.scenes} == {"source"}  # MapTracker's global ids
    refused = run_replay(store, nuscenes_root, pickle_path)
    assert {f.stage for f in refused.failures} == {"predict"} and "refusing to unpickle" in refused.failures[0].message


def metrics_cli(tmp_path: Path, frames: pa.Table, gt: pa.Table, predictions: pa.Table) -> dict:
    paths = {name: write_table(table, tmp_path / f"{name}.parquet")
             for name, table in (("frames", frames), ("gt", gt), ("pred", predictions))}
    out = tmp_path / "cli.json"
    argv = ["cmap", "--frames", str(paths["frames"]), "--gt", str(paths["gt"]), "--pred", str(paths["pred"]),
            "--roi", ROI.name, "--out", str(out)]
    assert metrics_main(["map", *argv[1:-2], "--out", str(tmp_path / "map.json")]) == 0
    assert metrics_main(argv) == 0
    return {"map": json.loads((tmp_path / "map.json").read_text())["pooled"]["map"],
            "cmap": json.loads(out.read_text())["pooled"]["cmap"]}


def test_a_noisy_maptracker_file_scores_in_the_pipeline_what_the_metrics_cli_gives(scenes, nuscenes_root, tmp_path):
    # Noise, dropped and truncated elements, false positives and id switches (simulate level 3),
    # written as MapTracker's two files: the JSON (no ids: derived) and the pickle (its global ids).
    store, frames, gt = scenes
    simulated = pa.concat_tables([
        simulate_scene(frames.filter(pc.equal(frames.column("scene_id"), scene)),
                       gt.filter(pc.equal(gt.column("scene_id"), scene)), noise_level(3, seed=4)) for scene in SCENES])
    assert simulated.column("track_id").null_count < simulated.num_rows
    for name, path, trust in (
            ("json", write_submission_json(simulated, frames, tmp_path / "submission_vector.json", roi=ROI,
                                           with_track_ids=False), False),
            ("pickle", write_pos_predictions(simulated, frames, tmp_path / "pos_predictions.pkl", roi=ROI), True)):
        result = run_replay(store, nuscenes_root, path, trust_pickle=trust)
        assert result.ok, result.failures
        pipeline = report(result)[1]["pooled"]
        # The CLI gets the file's rows as replayed, ids as the file gives them (null for the JSON:
        # its 'auto' mode derives them as MapTracker's tool does).
        replayed = pa.concat_tables([pa.Table.from_pylist([], schema=simulated.schema)] + [
            _raw_replay(path, frames, scene, trust) for scene in SCENES])
        cli = metrics_cli(tmp_path / name, frames, gt, replayed)
        for metric in ("map", "cmap"):
            assert pipeline[metric]["classes"] == cli[metric]["classes"], (name, metric)
            assert 0.05 < pipeline[metric]["mean"] < 0.95, (name, metric)  # noisy: neither 0 nor 1


def _raw_replay(path: Path, frames: pa.Table, scene: str, trust: bool) -> pa.Table:
    from histrackmap.predictors.replay import replay_scene

    return replay_scene(path, frames.filter(pc.equal(frames.column("scene_id"), scene)), trust_pickle=trust).predictions


def test_missing_frames_are_counted_in_the_report_and_a_scene_without_frames_fails(scenes, nuscenes_root, tmp_path):
    store, frames, gt = scenes
    predictions = gt_as_predictions(gt, np.full(gt.num_rows, 0.9))
    path = write_submission_json(predictions, frames, tmp_path / "submission_vector.json", roi=ROI)
    document = json.loads(path.read_text())
    tokens = dict(zip(zip(frames.column("scene_id").to_pylist(), frames.column("frame_index").to_pylist()),
                      frames.column("sample_token").to_pylist()))
    for frame in (1, 3):
        del document["results"][tokens[("scene-0103", frame)]]
    for (scene, _), token in tokens.items():
        if scene == "scene-0916":
            del document["results"][token]
    path.write_text(json.dumps(document))
    first = run_replay(store, nuscenes_root, path)
    assert [f.scene_id for f in first.failures] == ["scene-0916"] and first.failures[0].stage == "predict"
    assert str(path) in first.failures[0].message and "none of the 5 frames of scene scene-0916" in first.failures[0].message
    for result in (first, run_replay(store, nuscenes_root, path, note="again")):  # the second: predict cached
        rows, summary = report(result)
        by_scene = {r["scene_id"]: r for r in rows}
        assert by_scene["scene-0103"]["n_frames_missing"] == 2 and by_scene["scene-0103"]["mAP"] < 1.0
        assert by_scene["scene-0916"]["n_frames_missing"] is None and by_scene["scene-0916"]["error"]
        assert summary["inputs"]["n_frames_missing"] == 2
        assert summary["inputs"]["scenes_with_missing_frames"] == [
            {"dataset": "nuscenes", "scene_id": "scene-0103", "n_frames_missing": 2, "n_frames": 6}]
    assert "predict" not in result.executed_by_stage and result.executed_by_stage["report"] == 1


def test_av2_maptracker_and_maptrv2_3d_files_of_gt_score_one_and_centerlines_are_counted(av2_dataroot, tmp_path):
    # The shared AV2 log: MapTracker keys its frames by str(lidar timestamp), MapTRv2 by
    # <log_id>_<timestamp> and writes (x, y, z) points, with centerlines in its _w_centerline configs.
    pytest.importorskip("histrackmap.datasets.av2")
    store = ArtifactStore(tmp_path / "cache")
    dataset = (DatasetRef("av2", str(av2_dataroot), "val"),)
    extracted = run_plan(RunPlan(datasets=dataset), store, SyncExecutor(), progress=False)
    assert extracted.ok, extracted.failures
    frames = pa.concat_tables([extract.read_frames(s.refs["extract"]) for s in extracted.scenes])
    gt = pa.concat_tables([gt_tracks.read_gt(s.refs["gt_tracks"]) for s in extracted.scenes])
    (scene,) = set(gt.column("scene_id").to_pylist())
    predictions = predictions_table("av2", scene, gt.column("frame_index").to_numpy(), gt.column("class_id").to_numpy(),
                                    np.random.default_rng(5).uniform(0.5, 1.0, gt.num_rows),
                                    [np.asarray(p) for p in gt.column("points").to_pylist()])
    maptrv2 = write_maptr_json(predictions, frames, tmp_path / "av2map_results.json", z_m=-0.33)
    document = json.loads(maptrv2.read_text())
    centreline = {"pts": [[-30.0, 0.0, -0.33], [30.0, 0.0, -0.33]], "pts_num": 2, "cls_name": "centerline", "type": 3,
                  "confidence_level": 0.9}
    for entry in document["results"]:
        entry["vectors"].append(centreline)
    maptrv2.write_text(json.dumps(document))
    maptracker = write_submission_json(predictions, frames, tmp_path / "submission_vector.json", roi=ROI,
                                       with_track_ids=False)
    predict = {name: PredictConfig("replay", predictions=FileRef.of(path), tracker=TrackerConfig(), roi=ROI)
               for name, path in (("maptrv2", maptrv2), ("maptracker", maptracker))}
    for name, config in predict.items():
        result = run_plan(RunPlan(datasets=dataset, predict=config, merge=MergeStageConfig(),
                                  render=RenderConfig(png=False),
                                  evaluate=EvaluateConfig(MetricsConfig(roi=ROI, cmap_derive_track_ids="never")),
                                  report=ReportConfig(predictor="replay", splits=(("av2", "val"),))),
                          store, SyncExecutor(), progress=False)
        assert result.ok, result.failures
        (row,), summary = report(result)
        assert row["mAP"] == pytest.approx(1.0) and row["CmAP"] == pytest.approx(1.0) and row["GmAP"] >= 0.99, name
        assert row["n_frames_missing"] == 0
        skipped = frames.num_rows if name == "maptrv2" else 0
        assert row["n_pred_skipped"] == skipped and summary["inputs"]["n_pred_skipped"] == skipped
        assert summary["inputs"]["pred_skipped_by_class"] == ({"centerline": skipped} if skipped else {})


def test_cli_tracker_choice_reaches_the_predict_config(tmp_path, capsys):
    from histrackmap.metrics.track_ids import TRACKERS
    from pipelines.cli import TRACKER_CHOICES, _predict_config, build_parser

    assert TRACKER_CHOICES == TRACKERS
    path = tmp_path / "submission_vector.json"
    path.write_text('{"results": {}}')
    parser = build_parser()
    base = ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(tmp_path), "--predictions", str(path)]
    assert _predict_config(parser.parse_args(base), ("nuscenes",)).config.track_ids == "maptracker"  # replay's default
    chosen = _predict_config(parser.parse_args(base + ["--tracker", "history-map", "--max-missed-frames", "2"]),
                             ("nuscenes",)).config
    assert chosen.track_ids == "history-map" and chosen.tracker.max_missed_frames == 2
    simulate = _predict_config(parser.parse_args(["build-global-maps", "--predictor", "simulate"]),
                               ("av2", "nuscenes")).config
    assert simulate.track_ids == "history-map"  # the demo measures our tracker
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--tracker", "sort"])
    assert "invalid choice: 'sort'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="tracks its predictions itself"):
        PredictConfig("histrackmap", checkpoint=FileRef.of(path), track_ids="maptracker")
