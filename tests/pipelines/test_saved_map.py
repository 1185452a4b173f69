"""GlobalMapNet's saved global map replayed from the command line (`build-global-maps --predictions
MAP.json`): scored as a city map against the GT of the scenes it drove, on the two-scene straight road."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely

from data_specs.common import poses_to_numpy
from histrackmap.city.gt import CityGT, fold_gt_tracks, scene_gt_tracks
from pipelines.cache import ArtifactStore
from pipelines.cli import main
from pipelines.cli.saved_map import is_globalmapnet_map, scenes_driven
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages import extract, gt_tracks
from pipelines.stages.common import DatasetRef

CATEGORY = {0: "ped", 1: "lane", 2: "road"}  # GlobalMapNet's id2cat


def _quaternion_row(pose: np.ndarray) -> list[float]:
    """[x, y, z, qw, qx, qy, qz] of a yaw-only pose, as GlobalMapNet's MapBuilder.save_map writes poses."""
    yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
    return [float(pose[0, 3]), float(pose[1, 3]), 0.0, float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


@pytest.fixture(scope="module")
def gt_map(nuscenes_root, tmp_path_factory):
    """The two scenes' city GT and ego poses, written as a GlobalMapNet saved map (the oracle)."""
    store = ArtifactStore(tmp_path_factory.mktemp("gt-cache"))
    plan = RunPlan(datasets=(DatasetRef("nuscenes", str(nuscenes_root), "mini_val"),))
    result = run_plan(plan, store, SyncExecutor(), progress=False)
    gt, poses = CityGT("nuscenes", "singapore-onenorth"), []
    for scene in sorted(result.scenes, key=lambda s: s.scene.scene_id):
        frames = extract.read_frames(scene.refs["extract"])
        gt = fold_gt_tracks(gt, scene.scene.scene_id, scene_gt_tracks(frames, gt_tracks.read_gt(scene.refs["gt_tracks"])),
                            frames.num_rows)
        poses.append(poses_to_numpy(frames.column("ego2global")))
    elements = [{"category": CATEGORY[e.class_id], "details": {"score": 0.9},
                 "coords": shapely.get_coordinates(part.exterior if e.class_id == 0 else part).tolist()}
                for e in gt.elements for part in shapely.get_parts(e.geometry)]
    document = {"meta_info": {"location": "singapore-onenorth", "scene_name": "scene-0916"},
                "poses": [_quaternion_row(p) for p in np.concatenate(poses)], "map_elements": elements}
    return gt, document


def _argv(root: Path, saved: Path, cache: Path, out: Path) -> list[str]:
    return ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(root), "--split", "mini_val",
            "--predictions", str(saved), "--cache", str(cache), "--out", str(out), "--scheduler", "sync",
            "--no-progress"]


def test_a_saved_gt_map_scores_one_from_the_command_line(nuscenes_root, gt_map, tmp_path):
    gt, document = gt_map
    saved = tmp_path / "globalmapnet_map.json"
    saved.write_text(json.dumps(document))
    assert is_globalmapnet_map(saved)
    out = tmp_path / "out"
    assert main(_argv(nuscenes_root, saved, tmp_path / "cache", out)) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["predictor"] == "globalmapnet" and run["saved_map"]["gt_scenes"] == ["scene-0103", "scene-0916"]
    assert run["saved_map"]["GmAP"] == pytest.approx(1.0) and run["saved_map"]["GMN_mGAP"] == pytest.approx(1.0)
    folder = out / "city_maps" / "nuscenes-singapore-onenorth"
    metrics = json.loads((folder / "city_metrics.json").read_text())
    assert metrics["n_gt"] == len(gt.elements) and metrics["n_elements"] == len(document["map_elements"])
    assert (folder / "city_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert run["n_scenes"] == 2 and run["n_failed"] == 0


def test_a_saved_map_no_scene_drove_is_refused_naming_the_file(nuscenes_root, gt_map, tmp_path, capsys):
    _, document = gt_map
    moved = dict(document, poses=[[x + 500.0, y, *rest] for x, y, *rest in document["poses"]])
    saved = tmp_path / "elsewhere.json"
    saved.write_text(json.dumps(moved))
    assert main(_argv(nuscenes_root, saved, tmp_path / "cache", tmp_path / "out")) == 2
    assert f"{saved}: no scene of nuscenes/mini_val in singapore-onenorth drove its poses" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_scenes_driven_by_half_of_their_keyframes() -> None:
    saved = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    scenes = [("a", np.array([[0.1, 0.0], [5.0, 0.4], [20.0, 0.0]])),  # 2 of 3 within 0.5 m
              ("b", np.array([[0.0, 0.6], [5.0, 0.0], [30.0, 0.0], [40.0, 0.0]])),  # 1 of 4
              ("c", np.array([[10.0, 0.5], [50.0, 0.0]]))]  # 1 of 2: half
    assert scenes_driven(saved, scenes) == ["a", "c"]
