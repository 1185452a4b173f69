"""Replay end to end from files written here, by hand, the way each tool writes them (no code of
`histrackmap.predictors`: not our writers, not the readers' class tables or frame conversions), run
through `python -m pipelines build-global-maps --predictions FILE`, and scored against values
worked out by hand. A convention wrong in both our writer and our reader cannot pass here.

Each document follows the tool's code (woodfrog/maptracker ee8321f, hustvl/MapTR a6872d8 and its
`maptrv2` branch):

- MapTracker `submission_vector.json` (`plugin/datasets/base_dataset.py` `format_results`):
  `{"meta", "results": {token: {"vectors", "scores", "labels", "props", "track_vectors", ...}}}`,
  labels by the configs' `cat2id` (ped_crossing 0, divider 1, boundary 2), metres in the ego
  frame; nuScenes tokens are sample tokens, AV2 tokens `str(lidar timestamp)`. Its C-mAP tracks
  (`tools/tracking/prepare_pred_tracks.py`) take the rows with `score > 0.4` (`--thr` 0.4).
- MapTracker `pos_predictions.pkl`: a list of per-frame dicts, `vectors` an (N, 40) float32
  array (20 points), `labels`, `scores`, `global_ids`, `scene_name`, `local_idx`, `meta` (the
  frame's img_metas, with `token`).
- MapTR `nuscmap_results.json` (`nuscenes_map_dataset.py` `_format_bbox`): `{"meta", "results":
  [{"sample_token", "vectors": [{"pts", "pts_num", "cls_name", "type", "confidence_level"}]}]}`,
  `type` indexing `MAPCLASSES = (divider, ped_crossing, boundary)`, 20 points per vector, in the
  frame of the map patch MapTR cuts at the LiDAR pose (`lidar2global = ego2global @ lidar2ego`)
  and turns by minus the LiDAR's yaw (`quaternion_yaw`): computed here from the dataroot's own
  `ego_pose.json` and `calibrated_sensor.json`.
- MapTRv2 `av2map_results.json`: the same layout, tokens `<log_id>_<timestamp>`
  (`tools/maptrv2/custom_av2_map_converter.py`), (x, y, z) points in the ego frame, `type` 3 for
  the `_w_centerline` configs' centerline.

Expected values: ground truth given back as predictions is matched at every threshold, and every
prediction that is not ground truth scores below every one that is, so each class with GT has
AP 1 whatever else the file holds; C-mAP's AP of a class is 1 when its rows are tracked
(MapTracker's rule, or the file's own ids) and 0 when none is.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

import data_specs.scene_report
from pipelines.cache import ArtifactStore
from pipelines.cli import main
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages import extract, gt_tracks
from pipelines.stages.common import DatasetRef

pytestmark = pytest.mark.slow
GT_CLASS = {0: "ped_crossing", 1: "divider", 2: "boundary"}  # docs/data.md's class ids (MapTracker's)
MAPTRACKER_LABEL = {"ped_crossing": 0, "divider": 1, "boundary": 2}  # MapTracker configs' cat2id
MAPTR_TYPE = {"divider": 0, "ped_crossing": 1, "boundary": 2, "centerline": 3}  # MapTR(v2) MAPCLASSES order
REPORT_CLASS = {"ped_crossing": "ped", "divider": "div", "boundary": "bou"}  # scene_report column suffixes
MAPTRACKER_META = {"use_lidar": False, "use_camera": True, "use_radar": False, "use_map": False,
                   "use_external": False, "output_format": "vector"}


def extracted(root: Path, dataset: str, split: str, cache: Path) -> tuple[pa.Table, pa.Table]:
    """(frames, GT with track ids) of every scene, as the pipeline extracts them."""
    result = run_plan(RunPlan(datasets=(DatasetRef(dataset, str(root), split),)), ArtifactStore(cache),
                      SyncExecutor(), progress=False)
    assert result.ok, result.failures
    return (pa.concat_tables([extract.read_frames(s.refs["extract"]) for s in result.scenes]),
            pa.concat_tables([gt_tracks.read_gt(s.refs["gt_tracks"]) for s in result.scenes]))


@pytest.fixture(scope="module")
def nuscenes(nuscenes_root, tmp_path_factory):
    cache = tmp_path_factory.mktemp("replay-documents") / "cache"
    frames, gt = extracted(nuscenes_root, "nuscenes", "mini_val", cache)
    return nuscenes_root, cache, frames, gt


def resample(points: np.ndarray, n: int = 20) -> np.ndarray:
    """`n` points evenly spaced by arc length along the polyline (as the tools' fixed-size vectors)."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(steps)])
    at = np.linspace(0.0, along[-1], n)
    return np.column_stack([np.interp(at, along, points[:, 0]), np.interp(at, along, points[:, 1])])


def gt_by_frame(frames: pa.Table, gt: pa.Table) -> list[tuple[dict, list[dict]]]:
    """Each frame (a dict of its columns) and its GT elements (class name, points, track id), in order."""
    elements: dict[tuple[str, int], list[dict]] = {}
    for scene, frame, class_id, points, track in zip(*(gt.column(c).to_pylist() for c in (
            "scene_id", "frame_index", "class_id", "points", "gt_track_id"))):
        elements.setdefault((scene, frame), []).append(
            {"cls": GT_CLASS[class_id], "points": np.asarray(points, dtype=np.float64), "track": track})
    rows = frames.select(["dataset", "scene_id", "frame_index", "sample_token", "timestamp_ns", "local2global"])
    return [(row, elements.get((row["scene_id"], row["frame_index"]), [])) for row in rows.to_pylist()]


def decoys(rng: np.random.Generator, count: int, top_score: float) -> list[dict]:
    """What a network's unused queries look like: short lines anywhere, every score below `top_score`."""
    starts = rng.uniform([-30.0, -15.0], [30.0, 15.0], size=(count, 2))
    return [{"cls": GT_CLASS[int(rng.integers(0, 3))], "points": np.linspace(s, s + rng.uniform(-4, 4, 2), 20),
             "score": float(rng.uniform(0.0, top_score))} for s in starts]


def replay(root: Path, cache: Path, out: Path, path: Path, *, dataset: str, split: str, trust: bool = False) -> tuple:
    argv = ["build-global-maps", "--dataset", dataset, "--dataroot", str(root), "--split", split, "--predictions",
            str(path), "--cache", str(cache), "--out", str(out), "--scheduler", "sync", "--no-progress"]
    assert main(argv + (["--trust-pickle"] if trust else [])) == 0
    rows = data_specs.scene_report.validate(out / "scene_report.parquet").to_pylist()
    return rows, json.loads((out / "summary.json").read_text())


def classes_with_gt(gt: pa.Table, scene: str) -> set[str]:
    return {GT_CLASS[c] for c in pc.unique(gt.filter(pc.equal(gt.column("scene_id"), scene)).column("class_id"))
            .to_pylist()}


def assert_hand_values(rows: list[dict], gt: pa.Table, tracked: set[str]) -> None:
    """AP 1 for each class with GT; C-mAP's AP 1 for the `tracked` classes, 0 for the others; means over
    the classes with GT; no class without GT is scored."""
    assert rows
    for row in rows:
        present = classes_with_gt(gt, row["scene_id"])
        assert present, row["scene_id"]
        for cls, suffix in REPORT_CLASS.items():
            if cls not in present:
                assert row[f"AP_{suffix}"] is None and row[f"CAP_{suffix}"] is None, (row["scene_id"], cls)
                continue
            assert row[f"AP_{suffix}"] == pytest.approx(1.0), (row["scene_id"], cls)
            assert row[f"CAP_{suffix}"] == pytest.approx(1.0 if cls in tracked else 0.0), (row["scene_id"], cls)
        assert row["mAP"] == pytest.approx(1.0)
        assert row["CmAP"] == pytest.approx(len(present & tracked) / len(present)), row["scene_id"]
        assert row["n_frames_missing"] == 0 and row["error"] is None


# ---- MapTracker --------------------------------------------------------------------------------
def test_maptracker_submission_json_by_hand_tracks_the_rows_above_0_4_only(nuscenes, tmp_path):
    """Dividers at 0.30 (untracked by MapTracker's rule), crossings at 0.45, boundaries at 0.85, and
    60 decoy queries a frame under 0.30: mAP 1; C-mAP 1 for crossings and boundaries, 0 for dividers."""
    root, cache, frames, gt = nuscenes
    score = {"divider": 0.30, "ped_crossing": 0.45, "boundary": 0.85}
    rng = np.random.default_rng(0)
    results = {}
    for frame, elements in gt_by_frame(frames, gt):
        queries = [dict(e, score=score[e["cls"]]) for e in elements] + decoys(rng, 60, 0.29)
        rng.shuffle(queries)  # the network's query order, not sorted by anything
        results[frame["sample_token"]] = {
            "vectors": [q["points"].tolist() for q in queries], "scores": [q["score"] for q in queries],
            "labels": [MAPTRACKER_LABEL[q["cls"]] for q in queries], "props": [0.0] * len(queries),
            "track_vectors": [], "track_scores": [], "track_labels": []}
    path = tmp_path / "submission_vector.json"
    path.write_text(json.dumps({"meta": MAPTRACKER_META, "results": results}))
    rows, summary = replay(root, cache, tmp_path / "out", path, dataset="nuscenes", split="mini_val")
    assert_hand_values(rows, gt, tracked={"ped_crossing", "boundary"})
    assert [r["scene_id"] for r in rows] == ["scene-0103", "scene-0916"]
    assert summary["pooled"]["map"]["mean"] == pytest.approx(1.0)
    cmap = summary["pooled"]["cmap"]
    assert {cls: entry["AP"] for cls, entry in cmap["classes"].items()} == \
        pytest.approx({"ped_crossing": 1.0, "divider": 0.0, "boundary": 1.0})
    # C-mAP scores the tracked rows: every crossing and boundary, no divider, no decoy
    n_gt = {cls: int(pc.sum(pc.equal(gt.column("class_id"), cid)).as_py()) for cid, cls in GT_CLASS.items()}
    assert {cls: entry["n_pred"] for cls, entry in cmap["classes"].items()} == \
        {"ped_crossing": n_gt["ped_crossing"], "divider": 0, "boundary": n_gt["boundary"]}
    assert cmap["mean"] == pytest.approx(2 / 3)


def test_maptracker_pickle_by_hand_keeps_its_global_ids_whatever_the_scores(nuscenes, tmp_path):
    """The tracked queries with MapTracker's global ids, dividers at 0.30: ids from the file win,
    so every class's C-mAP AP is 1; 20 points a row as an (N, 40) float32 array."""
    root, cache, frames, gt = nuscenes
    score = {"divider": 0.30, "ped_crossing": 0.70, "boundary": 0.90}
    document = []
    for frame, elements in gt_by_frame(frames, gt):
        document.append({
            "vectors": np.stack([resample(e["points"]).reshape(-1) for e in elements]).astype(np.float32),
            "labels": np.array([MAPTRACKER_LABEL[e["cls"]] for e in elements]),
            "scores": np.array([score[e["cls"]] for e in elements], dtype=np.float32),
            "global_ids": np.array([e["track"] for e in elements]),
            "scene_name": frame["scene_id"], "local_idx": frame["frame_index"],
            "meta": {"token": frame["sample_token"], "scene_name": frame["scene_id"], "img_filenames": []}})
    path = tmp_path / "pos_predictions.pkl"
    path.write_bytes(pickle.dumps(document, protocol=pickle.HIGHEST_PROTOCOL))
    rows, summary = replay(root, cache, tmp_path / "out", path, dataset="nuscenes", split="mini_val", trust=True)
    assert_hand_values(rows, gt, tracked=set(GT_CLASS.values()))
    assert summary["pooled"]["cmap"]["mean"] == pytest.approx(1.0)


# ---- MapTR -------------------------------------------------------------------------------------
def lidar_patch_frames(root: Path, frames: pa.Table) -> dict[str, tuple[np.ndarray, float]]:
    """Per sample token, MapTR's map patch: the LiDAR's global (x, y) and its yaw, from the dataroot's
    JSON tables (`lidar2global = ego2global @ lidar2ego`, yaw of the LiDAR's x axis in global)."""
    tables = root / "v1.0-mini"

    def by_token(name: str) -> dict[str, dict]:
        return {r["token"]: r for r in json.loads((tables / f"{name}.json").read_text())}

    sample_data, ego_pose, calibrated = by_token("sample_data"), by_token("ego_pose"), by_token("calibrated_sensor")
    lidar = {sd["sample_token"]: sd for sd in sample_data.values()
             if sd["is_key_frame"] and sd["filename"].startswith("samples/LIDAR_TOP/")}
    found = {}
    for token in frames.column("sample_token").to_pylist():
        sd = lidar[token]
        ego2global = se3(ego_pose[sd["ego_pose_token"]])
        lidar2global = ego2global @ se3(calibrated[sd["calibrated_sensor_token"]])
        x_axis = lidar2global[:3, 0]
        found[token] = (lidar2global[:2, 3], float(np.arctan2(x_axis[1], x_axis[0])))
    return found


def se3(record: dict) -> np.ndarray:
    w, x, y, z = np.asarray(record["rotation"], dtype=np.float64) / np.linalg.norm(record["rotation"])
    matrix = np.eye(4)
    matrix[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    matrix[:3, 3] = record["translation"]
    return matrix


def test_maptr_nuscenes_results_by_hand_in_the_lidar_patch_frame(nuscenes, tmp_path):
    """The GT moved to global with the frame's pose, then into MapTR's patch frame (minus the LiDAR
    pose, turned by minus the LiDAR yaw); a list of results with 20-point vectors: mAP 1, C-mAP 1."""
    root, cache, frames, gt = nuscenes
    patches = lidar_patch_frames(root, frames)
    results = []
    for frame, elements in gt_by_frame(frames, gt):
        local2global = np.asarray(frame["local2global"], dtype=np.float64).reshape(4, 4)
        origin, yaw = patches[frame["sample_token"]]
        turn = np.array([[np.cos(-yaw), -np.sin(-yaw)], [np.sin(-yaw), np.cos(-yaw)]])
        vectors = []
        for element in elements:
            points = resample(element["points"])
            global_xy = points @ local2global[:2, :2].T + local2global[:2, 3]
            patch_xy = (global_xy - origin) @ turn.T
            vectors.append({"pts": patch_xy.tolist(), "pts_num": len(patch_xy), "cls_name": element["cls"],
                            "type": MAPTR_TYPE[element["cls"]], "confidence_level": 0.6})
        results.append({"sample_token": frame["sample_token"], "vectors": vectors})
    path = tmp_path / "nuscmap_results.json"
    path.write_text(json.dumps({"meta": {"use_camera": True, "use_lidar": False, "use_radar": False,
                                         "use_map": False, "use_external": False}, "results": results}))
    # MapTR's patch frame has x to the right and y forward: a divider 1.75 m to the left of the car
    # (ours: y = +1.75) has x near -1.75 there
    rows, summary = replay(root, cache, tmp_path / "out", path, dataset="nuscenes", split="mini_val")
    assert_hand_values(rows, gt, tracked=set(GT_CLASS.values()))


def test_maptrv2_and_maptracker_av2_results_by_hand(av2_dataroot, tmp_path):
    """The shared AV2 log. MapTRv2: tokens `<log_id>_<timestamp>`, (x, y, z) points, classes by `type`
    only, a centerline (type 3) per frame skipped and counted. MapTracker: tokens str(timestamp)."""
    pytest.importorskip("histrackmap.datasets.av2")
    cache = tmp_path / "cache"
    frames, gt = extracted(av2_dataroot, "av2", "val", cache)
    (log_id,) = set(frames.column("scene_id").to_pylist())
    maptrv2, maptracker = [], {}
    for frame, elements in gt_by_frame(frames, gt):
        vectors = [{"pts": np.column_stack([resample(e["points"]), np.full(20, -0.33)]).tolist(), "pts_num": 20,
                    "type": MAPTR_TYPE[e["cls"]], "confidence_level": 0.8} for e in elements]
        vectors.append({"pts": [[-30.0, 0.0, -0.33], [30.0, 0.0, -0.33]], "pts_num": 2, "type": MAPTR_TYPE["centerline"],
                        "confidence_level": 0.95})
        maptrv2.append({"sample_token": f"{log_id}_{frame['timestamp_ns']}", "vectors": vectors})
        maptracker[str(frame["timestamp_ns"])] = {
            "vectors": [e["points"].tolist() for e in elements], "scores": [0.8] * len(elements),
            "labels": [MAPTRACKER_LABEL[e["cls"]] for e in elements], "props": [0.0] * len(elements)}
    documents = {"av2map_results.json": {"meta": {"use_camera": True}, "results": maptrv2},
                 "submission_vector.json": {"meta": MAPTRACKER_META, "results": maptracker}}
    for name, document in documents.items():
        path = tmp_path / name
        path.write_text(json.dumps(document))
        rows, summary = replay(av2_dataroot, cache, tmp_path / name.split(".")[0], path, dataset="av2", split="val")
        assert_hand_values(rows, gt, tracked=set(GT_CLASS.values()))
        skipped = frames.num_rows if name == "av2map_results.json" else 0
        assert rows[0]["n_pred_skipped"] == skipped and summary["inputs"]["n_pred_skipped"] == skipped
        assert summary["inputs"]["pred_skipped_by_class"] == ({"centerline": skipped} if skipped else {})
