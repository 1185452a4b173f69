"""The tools' own layouts, built here by hand as their code writes them (replay_maptracker /
replay_maptr cite the lines): MapTracker's pos_predictions.pkl, MapTRv2's 3-D AV2 output with
centerlines, and our writers' files read back."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pyarrow as pa
import pytest

from histrackmap.geometry.se3 import se2_matrix
from histrackmap.predictors.replay import ReplayError, replay_scene
from histrackmap.predictors.replay_writers import write_maptr_json, write_pos_predictions, write_submission_json
from histrackmap.predictors.tables import frames_table, predictions_table
from histrackmap.types import Roi

ROI = Roi()  # 60 x 30


def frames_of(dataset: str, scene: str, n: int) -> pa.Table:
    poses = np.stack([se2_matrix(0.2 * i, 3.0 * i, 1.0 * i) for i in range(n)])
    timestamps = 315_970_000_000_000_000 + 100_000_000 * np.arange(n)
    tokens = [f"{scene}_{t}" for t in timestamps] if dataset == "av2" else [f"tok{i}" for i in range(n)]
    return frames_table(dataset, scene, poses, sample_tokens=tokens, timestamps_ns=timestamps)


def twenty(start, end) -> np.ndarray:
    return np.linspace(start, end, 20)


def maptracker_pos_frame(token: str, local_idx: int, normalised: list[np.ndarray], labels, scores, global_ids) -> dict:
    """One frame as MapTracker's base_dataset.format_results pickles it: v * roi + origin, (N, 40)."""
    roi, origin = np.array([60, 30]), -np.array([30.0, 15.0])
    vectors = np.stack([(v * roi + origin).reshape(-1) for v in normalised]) if normalised else np.zeros((0, 40))
    return {"vectors": vectors, "labels": np.asarray(labels, dtype=np.int64),
            "scores": np.asarray(scores, dtype=np.float32), "global_ids": np.asarray(global_ids, dtype=np.int64),
            "scene_name": "scene-0103", "local_idx": local_idx,
            "meta": {"token": token, "scene_name": "scene-0103", "ego2global_translation": [1.0, 2.0, 0.0]}}


def test_maptracker_pos_predictions_give_its_global_ids_and_need_trust(tmp_path):
    frames = frames_of("nuscenes", "scene-0103", 3)
    a = np.column_stack([np.linspace(0.5, 0.9, 20), np.full(20, 0.6)])  # normalised: x in [0, 1] of 60 m
    b = np.column_stack([np.full(20, 0.2), np.linspace(0.1, 0.4, 20)])
    document = [
        maptracker_pos_frame("tok0", 0, [a, b], [1, 2], [0.9, 0.7], [0, 1]),
        maptracker_pos_frame("tok1", 1, [], [], [], []),
        maptracker_pos_frame("tok2", 2, [b, a], [2, 1], [0.8, 0.95], [1, 3]),
    ]
    path = tmp_path / "pos_predictions.pkl"
    path.write_bytes(pickle.dumps(document, protocol=pickle.HIGHEST_PROTOCOL))
    with pytest.raises(ReplayError, match="refusing to unpickle"):
        replay_scene(path, frames)
    result = replay_scene(path, frames, trust_pickle=True)
    assert result.source_format == "pos_predictions" and result.n_frames_missing == 0
    table = result.predictions
    assert table.column("frame_index").to_pylist() == [0, 0, 2, 2]
    assert table.column("track_id").to_pylist() == [0, 1, 1, 3]
    assert table.column("class_id").to_pylist() == [1, 2, 2, 1]
    first = np.asarray(table.column("points").to_pylist()[0])
    # 0.5 * 60 - 30 = 0 m, 0.6 * 30 - 15 = 3 m; 0.9 * 60 - 30 = 24 m
    np.testing.assert_allclose(first[[0, -1]], [[0.0, 3.0], [24.0, 3.0]], atol=1e-9)


def test_prepare_pred_tracks_layout_and_bad_pickles(tmp_path):
    frames = frames_of("av2", "log-a", 2)
    line = twenty([0.0, 1.0], [10.0, 1.0])
    # prepare_pred_tracks.py: vectors as a list of (20, 2) arrays in metres, AV2 tokens str(timestamp)
    document = [{"vectors": [line], "global_ids": [5], "labels": [0], "scores": [0.5], "scene_name": "log-a",
                 "local_idx": i, "meta": {"token": str(315_970_000_000_000_000 + 100_000_000 * i)}} for i in range(2)]
    path = tmp_path / "pos_predictions_5.pkl"
    path.write_bytes(pickle.dumps(document))
    table = replay_scene(path, frames, trust_pickle=True).predictions
    assert table.column("track_id").to_pylist() == [5, 5]
    np.testing.assert_allclose(np.asarray(table.column("points").to_pylist()[1]), line)
    del document[1]["meta"]["token"]
    path.write_bytes(pickle.dumps(document))
    with pytest.raises(ReplayError, match=r"frame \[1\]: meta\.token: missing"):
        replay_scene(path, frames, trust_pickle=True)
    path.write_bytes(b"cmmcv_not_installed\nDataContainer\n.")  # protocol 0: a class of an absent module
    with pytest.raises(ReplayError, match="needs code this environment does not have"):
        replay_scene(path, frames, trust_pickle=True)


def test_maptrv2_av2_3d_points_drop_z_and_centerlines_are_skipped_and_counted(tmp_path):
    frames = frames_of("av2", "log-b", 2)
    ts = 315_970_000_000_000_000
    pts3 = np.column_stack([twenty(-10, 20), np.full(20, 2.0), np.full(20, -0.4)])
    centre = np.column_stack([twenty(-30, 30), np.zeros(20), np.zeros(20)])
    doc = {"meta": {"use_camera": True}, "results": [
        {"sample_token": f"log-b_{ts}", "vectors": [
            {"pts": pts3.tolist(), "pts_num": 20, "cls_name": "divider", "type": 0, "confidence_level": 0.7},
            {"pts": centre.tolist(), "pts_num": 20, "cls_name": "centerline", "type": 3, "confidence_level": 0.9},
        ]},
        {"sample_token": f"log-b_{ts + 100_000_000}", "vectors": [
            {"pts": centre.tolist(), "pts_num": 20, "type": 3, "confidence_level": 0.8},  # by MapTR's id only
            {"pts": pts3.tolist(), "pts_num": 20, "type": 2, "confidence_level": 0.3},
        ]},
    ]}
    path = tmp_path / "av2map_results.json"
    path.write_text(json.dumps(doc))
    result = replay_scene(path, frames)
    assert result.source_format == "maptr" and result.skipped == {"centerline": 2} and result.n_skipped == 2
    table = result.predictions
    assert table.column("class_id").to_pylist() == [1, 2]  # MapTR divider 0 -> ours 1, boundary 2 -> 2
    np.testing.assert_allclose(np.asarray(table.column("points").to_pylist()[0]), pts3[:, :2])  # AV2: ego frame
    doc["results"][0]["vectors"][0]["cls_name"] = "lane_divider"
    path.write_text(json.dumps(doc))
    with pytest.raises(ReplayError, match=r"vectors\[0\]\.cls_name: unknown map class name 'lane_divider'"):
        replay_scene(path, frames)


def sample(dataset: str, scene: str) -> pa.Table:
    rng = np.random.default_rng(3)
    lines = [np.column_stack([twenty(-29.9, 29.9), np.full(20, y)]) for y in (-14.9, 3.0, 14.9)]
    lines.append(np.array([[1.0, 1.0], [4.0, 1.0], [4.0, 5.0], [1.0, 5.0], [1.0, 1.0]]))  # a crossing
    return predictions_table(dataset, scene, [0, 0, 1, 1], [1, 2, 2, 0], rng.uniform(0.05, 0.95, 4), lines,
                             [3, None, 3, 8])


def test_maptracker_writers_round_trip_through_maptrackers_float32_normalisation(tmp_path):
    frames, predictions = frames_of("av2", "log-c", 2), sample("av2", "log-c")
    json_path = write_submission_json(predictions, frames, tmp_path / "submission_vector.json", roi=ROI,
                                      with_track_ids=False)
    document = json.loads(json_path.read_text())
    assert sorted(document["results"]) == [str(315_970_000_000_000_000), str(315_970_000_100_000_000)]  # AV2 keys
    assert "track_ids" not in document["results"][str(315_970_000_000_000_000)]
    replayed = replay_scene(json_path, frames).predictions
    assert replayed.column("track_id").null_count == 4
    points, replayed_points = predictions.column("points").to_pylist(), replayed.column("points").to_pylist()
    for given, back in zip(points, replayed_points):
        np.testing.assert_allclose(back, given, atol=5e-6)  # float32 of (p + 30) / 60.00001, times 60.00001
    pickle_path = write_pos_predictions(predictions, frames, tmp_path / "pos_predictions.pkl", roi=ROI)
    tracked = replay_scene(pickle_path, frames, trust_pickle=True).predictions
    assert tracked.column("track_id").to_pylist() == [3, 3, 8]  # the rows with a track id, as MapTracker's
    # Without the 1e-5 the pickle's x = (29.9 + 30) * 60 / 60.00001 - 30 = 29.9 - 9.98e-6 (by hand).
    x_end = np.asarray(tracked.column("points").to_pylist()[0])[-1, 0]
    assert x_end == pytest.approx(29.9 - 59.9 * 1e-5 / 60.00001, abs=4e-6)
    assert abs(x_end - 29.9) > 5e-6


def test_maptr_writer_uses_the_lidar_frame_for_nuscenes_and_z_for_maptrv2(tmp_path):
    frames, predictions = frames_of("nuscenes", "scene-0103", 2), sample("nuscenes", "scene-0103")
    path = write_maptr_json(predictions, frames, tmp_path / "nuscmap_results.json")
    first = json.loads(path.read_text())["results"][0]["vectors"][0]
    # ours (x forward, y left) = (-29.9, -14.9) -> MapTR's LiDAR frame (x right, y forward) = (14.9, -29.9)
    assert first["pts"][0] == pytest.approx([14.9, -29.9]) and first["cls_name"] == "divider" and first["type"] == 0
    back = replay_scene(path, frames).predictions
    for given, got in zip(predictions.column("points").to_pylist(), back.column("points").to_pylist()):
        np.testing.assert_allclose(got, given, atol=1e-12)
    assert back.column("class_id").to_pylist() == [1, 2, 2, 0]
    av2_frames, av2 = frames_of("av2", "log-d", 2), sample("av2", "log-d")
    path3 = write_maptr_json(av2, av2_frames, tmp_path / "av2map_results.json", z_m=-0.3)
    assert len(json.loads(path3.read_text())["results"][0]["vectors"][0]["pts"][0]) == 3
    assert json.loads(path3.read_text())["results"][0]["sample_token"] == f"log-d_{315_970_000_000_000_000}"
    back3 = replay_scene(path3, av2_frames).predictions
    assert back3.column("points").to_pylist() == av2.column("points").to_pylist()
