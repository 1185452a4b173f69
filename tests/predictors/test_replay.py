"""Replay of MapTracker / StreamMapNet / MapTR JSON and our Parquet: round trip, conversions, missing
frames, track ids, bad input. (The tools' other layouts: test_replay_formats.py.)"""

from __future__ import annotations

import json
import logging
import pickle
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from data_specs import predictions as predictions_spec
from data_specs.common import write_table
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.predictors.replay import (
    ReplayError, ReplayPredictor, load_predictions, replay_scene, write_submission_json,
)
from histrackmap.metrics.track_ids import resolve_track_ids
from histrackmap.predictors.base import Predictor, SceneInputs
from histrackmap.predictors.tables import frames_table, predictions_table
from histrackmap.types import ROI_60X30

SCENE = "scene-0103"


def frames_of(dataset: str = "nuscenes", n: int = 4, scene: str = SCENE, tokens=None) -> pa.Table:
    poses = np.stack([se2_matrix(0.1 * i, 2.0 * i, 0.5 * i) for i in range(n)])
    return frames_table(dataset, scene, poses, sample_tokens=tokens or [f"tok{i}" for i in range(n)],
                        timestamps_ns=1_000_000_000 + 100_000_000 * np.arange(n))


def sample_predictions(dataset: str = "nuscenes", scene: str = SCENE) -> pa.Table:
    rng = np.random.default_rng(0)
    frames = [0, 0, 0, 1, 3, 3]  # frame 2 has no predictions
    lines = [rng.uniform(-15, 15, size=(int(n), 2)) for n in (20, 2, 7, 20, 20, 5)]
    lines[2] = np.vstack([lines[2], lines[2][:1]])  # a closed crossing
    return predictions_table(dataset, scene, frames, [1, 2, 0, 1, 2, 1],
                             rng.uniform(0.0, 1.0, 6).astype(np.float32), lines, [3, None, 7, 3, None, 12])


def write_json(path: Path, document) -> Path:
    path.write_text(json.dumps(document))
    return path


def test_a_written_submission_replays_to_the_same_table(tmp_path):
    predictions, frames = sample_predictions(), frames_of()
    path = write_submission_json(predictions, frames, tmp_path / "out" / "submission_vector.json")
    result = replay_scene(path, frames)
    assert result.source_format == "submission_vector" and result.n_frames_missing == 0
    assert result.predictions.equals(predictions)
    assert load_predictions(path, frames).equals(predictions)
    document = json.loads(path.read_text())
    assert document["meta"]["output_format"] == "vector"
    assert document["results"]["tok2"] == {"vectors": [], "scores": [], "labels": [], "props": [], "track_ids": []}
    assert [p.name for p in path.parent.iterdir()] == ["submission_vector.json"]  # no temp file left


def test_maptracker_submission_labels_ids_or_names_and_missing_frames_counted(tmp_path, caplog):
    frames = frames_of(n=3)
    doc = {"meta": {"output_format": "vector"}, "results": {
        "tok0": {"vectors": [[[0.0, 1.0], [5.0, 1.0]], [[1.0, -2.0], [1.0, 3.0], [2.0, 3.0]]],
                 "scores": [0.8, 0.3], "labels": [1, "boundary"], "props": [0, 0]},
        "tok2": {"vectors": [[0.0, 0.0, 1.0, 1.0]], "scores": [0.5], "labels": ["ped_crossing"]},
        "other-scene-token": {"vectors": [], "scores": [], "labels": []},
    }}
    path = write_json(tmp_path / "submission_vector.json", doc)
    with caplog.at_level(logging.WARNING):
        result = replay_scene(path, frames)
    assert result.n_frames_missing == 1 and result.missing_tokens == ("tok1",)
    assert "1 of the 3 frames of scene scene-0103" in caplog.text
    table = result.predictions
    assert table.column("frame_index").to_pylist() == [0, 0, 2]
    assert table.column("class_id").to_pylist() == [1, 2, 0]
    assert table.column("track_id").null_count == 3
    assert table.column("points").to_pylist()[2] == [[0.0, 0.0], [1.0, 1.0]]  # flat list accepted
    np.testing.assert_allclose(table.column("score").to_numpy(), [0.8, 0.3, 0.5], rtol=1e-6)


def test_av2_keys_by_lidar_timestamp_or_log_and_timestamp(tmp_path):
    frames = frames_of("av2", n=2, scene="adcf7d18", tokens=["a", "b"])
    doc = {"results": {"1000000000": {"vectors": [[[1.0, 2.0], [3.0, 4.0]]], "scores": [0.9], "labels": [2]},
                       "adcf7d18_1100000000": {"vectors": [[[5.0, 6.0], [7.0, 8.0]]], "scores": [0.7], "labels": [1]}}}
    table = load_predictions(write_json(tmp_path / "s.json", doc), frames)
    assert table.column("frame_index").to_pylist() == [0, 1]
    assert table.column("dataset").to_pylist() == ["av2", "av2"]


def test_maptr_nuscenes_results_are_turned_into_our_frame_and_classes(tmp_path):
    frames = frames_of(n=2)
    doc = {"meta": {"use_camera": True}, "results": [
        {"sample_token": "tok0", "vectors": [
            # MapTR LiDAR patch frame: x right in [-15, 15], y forward in [-30, 30].
            {"pts": [[2.0, 10.0], [2.0, 20.0]], "pts_num": 2, "cls_name": "divider", "type": 0, "confidence_level": 0.9},
            {"pts": [[-1.0, 0.0], [1.0, 0.0]], "pts_num": 2, "type": 1, "confidence_level": 0.4},  # type 1 = crossing
            {"pts": [[-3.0, -5.0], [-3.0, 5.0]], "pts_num": 2, "type": 2, "confidence_level": 0.6},
        ]},
        {"sample_token": "tok1", "vectors": []},
    ]}
    table = load_predictions(write_json(tmp_path / "nuscmap_results.json", doc), frames)
    # Ours: x forward, y left: (x, y)_maptr -> (y, -x).
    assert table.column("points").to_pylist()[0] == [[10.0, -2.0], [20.0, -2.0]]
    assert table.column("points").to_pylist()[2] == [[-5.0, 3.0], [5.0, 3.0]]
    assert table.column("class_id").to_pylist() == [1, 0, 2]


def test_maptr_av2_results_are_already_x_forward(tmp_path):
    frames = frames_of("av2", n=1, scene="log1", tokens=["t"])
    doc = {"results": {"log1_1000000000": {"vectors": [
        {"pts": [[2.0, 10.0], [3.0, 10.0]], "cls_name": "boundary", "confidence_level": 0.5}]}}}
    table = load_predictions(write_json(tmp_path / "av2map_results.json", doc), frames)
    assert table.column("points").to_pylist() == [[[2.0, 10.0], [3.0, 10.0]]]


def test_our_parquet_is_replayed_for_its_scene_only(tmp_path):
    both = pa.concat_tables([sample_predictions(scene="other"), sample_predictions()])
    path = write_table(both, tmp_path / "predictions.parquet", validate=predictions_spec.validate)
    result = replay_scene(path, frames_of())
    assert result.source_format == "parquet"
    assert result.predictions.equals(sample_predictions())


def test_replay_predictor_gives_the_files_rows_and_the_tracker_gives_ids_as_maptracker_or_history_map(tmp_path):
    frames = frames_of(n=5)
    line = [[-20.0, 2.0], [20.0, 2.0]]
    scores = [0.9, 0.9, 0.3, 0.9, 0.41]
    doc = {"results": {f"tok{i}": {"vectors": [line], "scores": [scores[i]], "labels": [1]} for i in range(5)}}
    path = write_json(tmp_path / "s.json", doc)
    raw = load_predictions(path, frames)
    # Default: MapTracker's derivation (prepare_pred_tracks.py): rows with score > 0.4 are tracked,
    # the 0.3 row stays an untracked detection; every row is kept.
    # The same line every frame: the tracked rows (0.9, 0.9, 0.9, 0.41) match each other, the 0.3
    # row in between breaks nothing (MapTracker matches against the previous 5 frames): one track.
    replayed = ReplayPredictor(path).predict_scene(SceneInputs(frames))
    assert isinstance(ReplayPredictor(path), Predictor) and replayed.predictions.equals(raw)  # ids: none in the file
    assert replayed.notes == {"source_format": "submission_vector", "n_frames_missing": 0, "n_pred_skipped": 0,
                              "pred_skipped": {}}
    out, how = resolve_track_ids(frames, raw, "maptracker", roi=ROI_60X30)
    assert how == "maptracker" and out.column("track_id").to_pylist() == [0, 0, None, 0, 0]
    assert out.drop_columns(["track_id"]).equals(raw.drop_columns(["track_id"]))
    history, how = resolve_track_ids(frames, raw, "history-map", roi=ROI_60X30)
    assert how == "history-map" and len(history) == 5 and history.column("track_id").is_null().to_pylist()[2] is True
    untracked, how = resolve_track_ids(frames, raw, None, roi=ROI_60X30)
    assert how == "none" and untracked.column("track_id").null_count == 5
    with pytest.raises(ValueError, match="unknown tracker 'sort'"):
        resolve_track_ids(frames, raw, "sort", roi=ROI_60X30)


def test_ids_from_the_file_win_over_any_tracker(tmp_path):
    frames = frames_of(n=3)
    doc = {"results": {f"tok{i}": {"vectors": [[[0.0, 1.0], [5.0, 1.0]], [[0.0, -3.0], [5.0, -3.0]]],
                                   "scores": [0.9, 0.2], "labels": [1, 2], "track_ids": [7, None]} for i in range(3)}}
    path = write_json(tmp_path / "s.json", doc)
    raw = ReplayPredictor(path).predict_scene(SceneInputs(frames)).predictions
    for tracker in ("maptracker", "history-map"):
        out, how = resolve_track_ids(frames, raw, tracker, roi=ROI_60X30)
        assert how == "source" and out.column("track_id").to_pylist() == [7, None] * 3


@pytest.mark.parametrize("document, message", [
    ({"results": {"tok0": {"vectors": [[[0, 0], [1, 1]]], "scores": [0.5], "labels": ["lane_centre"]}}},
     r"sample tok0 \(scene scene-0103\): labels\[0\]: unknown map class name 'lane_centre'"),
    ({"results": {"tok0": {"vectors": [[[0, 0], [1, 1]]], "scores": [0.5], "labels": [7]}}},
     r"labels\[0\]: unknown class id 7"),
    ({"results": {"tok0": {"vectors": [[[0, 0], [1e400, 1]]], "scores": [0.5], "labels": [1]}}},
     r"sample tok0 \(scene scene-0103\): vectors\[0\]\[1\]: non-finite coordinate"),
    ({"results": {"tok0": {"vectors": [[[0, 0]]], "scores": [0.5], "labels": [1]}}},
     r"vectors\[0\]: a polyline needs at least 2 points"),
    ({"results": {"tok0": {"vectors": [[[0, 0], [1, 1]]], "scores": [], "labels": [1]}}},
     r"fields differ in length \(vectors 1, scores 0, labels 1\)"),
    ({"results": {"tok0": {"vectors": [[[0, 0], ["a", 1]]], "scores": [0.5], "labels": [1]}}},
     r"vectors\[0\]: expected a list of \[x, y\] numbers"),
    ({"results": {"tok0": {"vectors": [[[0, 0], [1, 1]]], "scores": [None], "labels": [1]}}},
     r"scores\[0\]: expected a number"),
    ({"results": [{"sample_token": "tok0", "vectors": [{"pts": [[0, 0], [1, 1]], "cls_name": "car",
                                                         "confidence_level": 0.5}]}]},
     r"sample tok0 \(scene scene-0103\): vectors\[0\]\.cls_name: unknown map class name 'car'"),
    ({"results": [{"sample_token": "tok0", "vectors": [{"pts": [[0, 0], [1, 1]], "type": 4,
                                                         "confidence_level": 0.5}]}]},
     r"vectors\[0\]\.type: unknown class id 4 \(known: .*3: 'centerline'"),
    ({"vectors": []}, r"expected an object with a 'results' field"),
])
def test_bad_submissions_name_file_sample_scene_and_field(tmp_path, document, message):
    path = write_json(tmp_path / "bad.json", document)
    with pytest.raises(ReplayError, match=message) as error:
        load_predictions(path, frames_of(n=1))
    assert str(path) in str(error.value)


def test_nan_written_by_python_json_is_rejected(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text('{"results": {"tok0": {"vectors": [[[0, NaN], [1, 1]]], "scores": [0.5], "labels": [1]}}}')
    with pytest.raises(ReplayError, match=r"vectors\[0\]\[0\]: non-finite coordinate"):
        load_predictions(path, frames_of(n=1))


def test_malformed_json_names_the_file_and_position(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"results": {"tok0": {"vectors": [[[0, 0], [1, 1]]],\n "scores": [0.5 "labels": [1]}}}')
    with pytest.raises(ReplayError, match=r"broken\.json: malformed JSON at line 2 column"):
        load_predictions(path, frames_of(n=1))
    with pytest.raises(ReplayError, match="no such prediction file"):
        load_predictions(tmp_path / "absent.json", frames_of(n=1))


def test_pickles_are_refused_unless_trusted(tmp_path):
    path = tmp_path / "submission_vector.pkl"
    document = {"results": {"tok0": {"vectors": [np.array([[0.0, 0.0], [1.0, 1.0]])], "scores": np.array([0.5]),
                                     "labels": np.array([2])}}}
    path.write_bytes(pickle.dumps(document))
    with pytest.raises(ReplayError, match="refusing to unpickle"):
        load_predictions(path, frames_of(n=1))
    table = load_predictions(path, frames_of(n=1), trust_pickle=True)
    assert table.column("class_id").to_pylist() == [2]


def test_a_file_without_any_frame_of_the_scene_is_an_error_naming_file_and_scene(tmp_path):
    path = write_json(tmp_path / "s.json", {"results": {"elsewhere": {"vectors": [], "scores": [], "labels": []}}})
    with pytest.raises(ReplayError, match=r"s\.json: none of the 2 frames of scene scene-0103 is in this "
                                          r"submission_vector file \(first sample token: tok0\)"):
        replay_scene(path, frames_of(n=2))
    parquet = write_table(sample_predictions(scene="other"), tmp_path / "p.parquet", validate=predictions_spec.validate)
    with pytest.raises(ReplayError, match=r"p\.parquet: no prediction of scene scene-0103"):
        replay_scene(parquet, frames_of())


def test_writer_rejects_predictions_without_a_frame(tmp_path):
    with pytest.raises(ValueError, match=r"scene scene-0103, frame 3\) has no frame"):
        write_submission_json(sample_predictions(), frames_of(n=3), tmp_path / "s.json")
    assert not (tmp_path / "s.json").exists()
