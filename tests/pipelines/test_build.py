"""The whole DAG (index .. report): caching across runs, exact re-runs after a config change,
replayed GT scoring 1, a failing scene reported, and the build-global-maps command's outputs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import data_specs.scene_report
from data_specs.common import write_table
from histrackmap.merge.config import MergeConfig
from histrackmap.metrics import MetricsConfig
from histrackmap.predictors.simulate import noise_level
from histrackmap.tracking import TrackerConfig
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages.common import DatasetRef
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import FileRef, PredictConfig
from pipelines.stages.report import ReportConfig

ALL_STAGES = {"index": 1, "extract": 2, "gt_tracks": 2, "predict": 2, "merge": 2, "evaluate": 2, "render": 2,
              "report": 1}


def build_plan(root, *, predict: PredictConfig | None = None, merge: MergeConfig | None = None) -> RunPlan:
    predict = predict or PredictConfig("simulate", simulate=noise_level(1, emit_track_ids=False),
                                       tracker=TrackerConfig())
    return RunPlan(datasets=(DatasetRef("nuscenes", str(root), "mini_val"),), predict=predict,
                   merge=MergeStageConfig(merge=merge or MergeConfig()),
                   evaluate=EvaluateConfig(MetricsConfig()),
                   report=ReportConfig(predictor=predict.predictor, splits=(("nuscenes", "mini_val"),)))


@pytest.fixture(scope="module")
def built(nuscenes_root, tmp_path_factory):
    store = ArtifactStore(tmp_path_factory.mktemp("cache"))
    result = run_plan(build_plan(nuscenes_root), store, SyncExecutor(), progress=False)
    return store, result


def report_rows(result) -> list[dict]:
    return data_specs.scene_report.validate(result.report.file("scene_report.parquet")).to_pylist()


def test_first_run_executes_every_stage_and_reports_each_scene(built):
    _, result = built
    assert result.ok, result.failures
    assert result.executed_by_stage == ALL_STAGES
    rows = report_rows(result)
    assert [r["scene_id"] for r in rows] == ["scene-0103", "scene-0916"]
    for row, scene in zip(rows, result.scenes):
        assert row["predictor"] == "simulate" and row["split"] == "mini_val" and row["error"] is None
        assert row["n_frames"] == scene.scene.n_frames == scene.refs["extract"].meta["n_frames"]
        for column in ("mAP", "CmAP", "GmAP"):
            assert 0.0 < row[column] <= 1.0
        for stage in ("extract", "gt_tracks", "predict", "merge", "evaluate"):
            assert row[f"key_{stage}"] == scene.refs[stage].key
        assert all(row[f"seconds_{stage}"] is None for stage in ("extract", "predict", "merge", "evaluate"))
        assert row["n_gt_div"] >= 1
        assert scene.refs["predict"].meta["tracked_by_history_map"] is True
    summary = json.loads(result.report.file("summary.json").read_text())
    assert summary["n_scenes"] == 2 and summary["n_failed"] == 0 and summary["errors"] == []
    assert set(summary["pooled"]) == {"map", "cmap", "gmap"}
    assert summary["by_dataset"]["nuscenes"]["pooled"] == summary["pooled"]


def test_second_run_executes_no_stage(built, nuscenes_root):
    store, first = built
    again = run_plan(build_plan(nuscenes_root), store, SyncExecutor(), progress=False)
    assert again.executed == 0
    assert again.report.key == first.report.key


def test_merge_config_change_reruns_merge_evaluate_report_only(built, nuscenes_root):
    store, first = built
    changed = run_plan(build_plan(nuscenes_root, merge=MergeConfig(simplify_m=0.3)), store, SyncExecutor(),
                       progress=False)
    assert changed.ok and changed.executed_by_stage == {"merge": 2, "evaluate": 2, "render": 2, "report": 1}
    for before, after in zip(first.scenes, changed.scenes):
        assert after.refs["predict"].key == before.refs["predict"].key
        assert after.refs["merge"].key != before.refs["merge"].key


def test_simulator_seed_change_reruns_from_predict(built, nuscenes_root):
    store, _ = built
    predict = PredictConfig("simulate", simulate=noise_level(1, seed=7, emit_track_ids=False), tracker=TrackerConfig())
    changed = run_plan(build_plan(nuscenes_root, predict=predict), store, SyncExecutor(), progress=False)
    assert changed.ok and changed.executed_by_stage == {"predict": 2, "merge": 2, "evaluate": 2, "render": 2, "report": 1}


def test_ground_truth_replayed_scores_one(built, nuscenes_root, tmp_path):
    store, first = built
    gt = pa.concat_tables([pq.read_table(s.refs["gt_tracks"].file("gt_instances.parquet")) for s in first.scenes])
    predictions = pa.table({
        "dataset": gt.column("dataset"), "scene_id": gt.column("scene_id"), "frame_index": gt.column("frame_index"),
        "class_id": gt.column("class_id"), "score": pa.array(np.ones(gt.num_rows), pa.float32()),
        "track_id": gt.column("gt_track_id"), "points": gt.column("points"),
    })
    path = write_table(predictions, tmp_path / "gt_predictions.parquet")
    replay = PredictConfig("replay", predictions=FileRef.of(path), tracker=TrackerConfig())
    result = run_plan(build_plan(nuscenes_root, predict=replay), store, SyncExecutor(), progress=False)
    assert result.ok, result.failures
    assert result.executed_by_stage == {"predict": 2, "merge": 2, "evaluate": 2, "render": 2, "report": 1}
    for row in report_rows(result):
        assert row["predictor"] == "replay"
        assert row["mAP"] == pytest.approx(1.0) and row["CmAP"] == pytest.approx(1.0)
        assert row["GmAP"] >= 0.99
    for scene in result.scenes:
        assert scene.refs["predict"].meta["n_frames_missing"] == 0
        assert scene.refs["predict"].meta["track_ids"] == "source"  # the file's ids win
        assert scene.refs["predict"].meta["tracked_by_history_map"] is False


def test_build_cli_reports_a_failing_scene_and_keeps_the_good_one(av2_log_copy, tmp_path, capsys):
    pytest.importorskip("histrackmap.viz.global_map_png", reason="the global map PNG renderer is not there yet")
    from pipelines.cli import main

    good, bad = "11111111-0000-4000-8000-000000000001", "22222222-0000-4000-8000-000000000002"
    root = tmp_path / "av2"
    av2_log_copy(root, good)
    bad_log = av2_log_copy(root, bad)
    (map_file,) = (bad_log / "map").glob("log_map_archive_*.json")
    map_file.write_text(map_file.read_text()[:1000])
    out = tmp_path / "out"
    argv = ["build-global-maps", "--dataset", "av2", "--dataroot", str(root), "--split", "val", "--predictor",
            "simulate", "--out", str(out), "--cache", str(tmp_path / "cache"), "--scheduler", "sync", "--no-progress"]
    assert main(argv) == 1
    rows = {r["scene_id"]: r for r in data_specs.scene_report.validate(out / "scene_report.parquet").to_pylist()}
    assert rows[bad]["error"].startswith("extract: DatasetError: ") and "truncated" in rows[bad]["error"]
    assert rows[bad]["mAP"] is None and rows[bad]["key_extract"] is None
    assert rows[good]["error"] is None and 0.0 < rows[good]["mAP"] <= 1.0
    assert sorted(p.name for p in (out / "global_maps").iterdir()) == [f"{good}.parquet", f"{good}.png"]
    from histrackmap.merge.geoparquet import read_global_map

    assert read_global_map(out / "global_maps" / f"{good}.parquet").num_rows == rows[good]["n_pred_div"] + \
        rows[good]["n_pred_bou"] + rows[good]["n_pred_ped"]
    assert (out / "global_maps" / f"{good}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the published report has the seconds the artifact leaves out: the manifests' compute times
    run = json.loads((out / "run.json").read_text())
    (good_entry,) = [s for s in run["artifacts"]["scenes"] if s["scene_id"] == good]
    for stage in ("extract", "predict", "merge", "evaluate"):
        assert rows[good][f"seconds_{stage}"] == pytest.approx(good_entry["seconds"][stage], abs=1e-6) and \
            rows[good][f"seconds_{stage}"] > 0
    assert rows[bad]["seconds_extract"] is None
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_failed"] == 1 and summary["errors"][0]["scene_id"] == bad
    assert run["predictor"] == "simulate" and run["failures"][0]["scene_id"] == bad
    assert run["artifacts"]["report"] and run["executed_by_stage"]["report"] == 1
    assert "failed: scene 22222222" in capsys.readouterr().err
    # a second run computes nothing new and fails the same way
    assert main(argv) == 1
    assert json.loads((out / "run.json").read_text())["executed"] == 0


@pytest.mark.parametrize("extra, message", [
    ([], "choose a predictor"),
    (["--predictor", "replay"], "--predictor replay needs --predictions FILE"),
    (["--predictor", "histrackmap"], "--predictor histrackmap needs --checkpoint FILE"),
    (["--predictions", "/no/such/file.json"], "/no/such/file.json: no such file"),
    (["--checkpoint", "/no/model.safetensors", "--tracker", "maptracker"], "--tracker applies to replay and simulate"),
])
def test_build_cli_predictor_errors(nuscenes_root, tmp_path, capsys, extra, message):
    from pipelines.cli import main

    argv = ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
            "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache"), "--scheduler", "sync"]
    assert main(argv + extra) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "cache").exists()  # nothing was computed


def test_build_runs_the_network_predictor_from_a_checkpoint(nuscenes_root, tmp_path):
    """--checkpoint runs histrackmap.model over each scene; its track ids reach merge and the report."""
    import dataclasses

    import torch

    from histrackmap.model.checkpoint import save_checkpoint
    from histrackmap.model.config import ModelConfig
    from histrackmap.model.model import HisTrackMap
    from pipelines.cli import main

    torch.manual_seed(0)
    config = dataclasses.replace(
        ModelConfig.tiny(), name="test", image_height=32, image_width=64, bev_cell_m=3.0,
        backbone_widths=(8, 16, 16, 16), backbone_stem_channels=8, norm_groups=4, fpn_channels=16,
        bev_channels=16, bev_heads=2, bev_points_per_level=4, bev_ffn_channels=32, num_queries=4,
        decoder_channels=32, decoder_heads=2, decoder_ffn_channels=64, fusion_heads=2, fusion_max_samples=16,
        tau_det=0.005, tau_track=0.005)  # untrained scores sit near 0.01: keep every query
    checkpoint = tmp_path / "model.safetensors"
    save_checkpoint(checkpoint, HisTrackMap(config), data_fingerprint="test")
    out = tmp_path / "out"
    argv = ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
            "--checkpoint", str(checkpoint), "--out", str(out), "--cache", str(tmp_path / "cache"),
            "--scheduler", "sync", "--no-progress"]
    assert main(argv) == 0
    report = pq.read_table(out / "scene_report.parquet").to_pylist()
    assert [row["predictor"] for row in report] == ["histrackmap", "histrackmap"]
    assert all(row["error"] is None for row in report)
    # 6 and 5 keyframes, every query kept: 4 tracks per frame continue, 4 are born
    n_pred = {row["scene_id"]: sum(row[f"n_pred_{c}"] for c in ("ped", "div", "bou")) for row in report}
    assert all(count > 0 for count in n_pred.values())
    # the sidecar (config, thresholds) is part of the checkpoint's identity: editing it re-runs predict
    assert json.loads((out / "run.json").read_text())["executed_by_stage"]["predict"] == 2
    assert main(argv) == 0
    assert json.loads((out / "run.json").read_text())["executed"] == 0
    sidecar = checkpoint.with_suffix(".json")
    sidecar.write_text(sidecar.read_text() + "\n")
    assert main(argv) == 0
    assert json.loads((out / "run.json").read_text())["executed_by_stage"].get("predict") == 2


def test_demo_takes_no_dataroot(tmp_path, capsys):
    from pipelines.cli import main

    assert main(["build-global-maps", "--dataroot", str(tmp_path), "--cache", str(tmp_path / "c"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "--dataroot is not used with --dataset demo" in capsys.readouterr().err


def test_plan_refuses_half_a_build(nuscenes_root):
    plan = build_plan(nuscenes_root)
    with pytest.raises(ValueError, match="go together"):
        dataclasses.replace(plan, report=None)


def test_a_drawing_change_reruns_render_and_report_only(built, nuscenes_root):
    from histrackmap.viz.global_map_png import RenderStyle
    from pipelines.stages.render import RenderConfig

    store, first = built
    plan = dataclasses.replace(build_plan(nuscenes_root), render=RenderConfig(style=RenderStyle(pixels_per_m=6.0)))
    changed = run_plan(plan, store, SyncExecutor(), progress=False)
    assert changed.ok and changed.executed_by_stage == {"render": 2, "report": 1}
    for before, after in zip(first.scenes, changed.scenes):
        assert after.refs["evaluate"].key == before.refs["evaluate"].key
        assert after.refs["render"].key != before.refs["render"].key


def test_build_outputs_copy_the_overlaid_pngs_and_the_report_page(built, tmp_path):
    from pipelines.outputs import write_build_outputs

    _, result = built
    out = tmp_path / "out"
    write_build_outputs(result, out, command="build-global-maps")
    assert sorted(p.name for p in out.iterdir()) == ["global_maps", "report.html", "run.json", "scene_report.parquet",
                                                     "summary.json"]
    for scene in result.scenes:
        png = out / "global_maps" / f"{scene.scene.scene_id}.png"
        assert png.read_bytes() == scene.refs["render"].file("global_map.png").read_bytes()
        assert scene.refs["render"].meta["overlay"] is True
        matches = pq.read_table(scene.refs["evaluate"].file("gmap_matches.parquet"))
        global_map = pq.read_table(scene.refs["merge"].file("global_map.parquet"))
        assert sorted(matches.column("instance_id").to_pylist()) == sorted(global_map.column("instance_id").to_pylist())
    page = (out / "report.html").read_text()
    assert page == result.report.file("report.html").read_text()
    assert page.count('<script type="application/json" id="view-') == len(result.scenes)
    assert all(f">{s.scene.scene_id}<" in page for s in result.scenes)
