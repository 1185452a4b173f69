"""`HistoryMapTracker` frame by frame: map values, valid cells, the track snapshot."""

from __future__ import annotations

import numpy as np
import pytest

from histrackmap.geometry.se3 import se2_matrix
from histrackmap.tracking import NO_TRACK, FramePredictions, HistoryMapTracker, TrackerConfig


def frame(lines: list[np.ndarray], classes: list[int], scores: list[float], model_ids=None) -> FramePredictions:
    flat = np.concatenate(lines) if lines else np.zeros((0, 2))
    offsets = np.concatenate([[0], np.cumsum([len(line) for line in lines])]).astype(np.int64)
    ids = np.full(len(lines), NO_TRACK, dtype=np.int64) if model_ids is None else np.asarray(model_ids, np.int64)
    return FramePredictions(flat, offsets, np.asarray(classes, np.int8), np.asarray(scores, np.float32), ids)


LINE = np.array([[-10.0, 0.3], [10.0, 0.3]])  # row 25, columns 33..66


def test_maps_follow_the_update_rule_and_valid_cells_are_above_tau_map():
    tracker = HistoryMapTracker(TrackerConfig(raster_thickness_px=1))
    assert tracker.step(np.eye(4), frame([LINE], [1], [0.8])).tolist() == [0]
    maps = tracker.history_maps()
    assert maps.shape == (1, 50, 100)
    assert maps[0, 25, 33:67].min() == pytest.approx(0.8) and maps[0].sum() == pytest.approx(0.8 * 34)
    # Same place next frame with 0.6: max(0.95 * 0.8, 0.6) = 0.76.
    tracker.begin_frame(np.eye(4))
    valid = tracker.valid_maps()
    assert valid.shape == (1, 50, 100) and valid.sum() == 34 and valid[0, 25, 33:67].all()
    assert tracker.associate_and_update(frame([LINE], [1], [0.6])).tolist() == [0]
    assert tracker.history_maps()[0, 25, 40] == pytest.approx(0.76)
    (track,) = tracker.tracks()
    assert (track.track_id, track.class_id, track.first_frame, track.from_model) == (0, 1, 0, False)
    assert track.scores == pytest.approx((0.8, 0.6))
    assert track.polyline_xy.shape == (20, 2)
    with pytest.raises(RuntimeError):
        tracker.valid_maps()


def test_track_polyline_and_map_move_with_the_ego():
    tracker = HistoryMapTracker(TrackerConfig())
    tracker.step(np.eye(4), frame([LINE], [1], [0.9]))
    tracker.begin_frame(se2_matrix(0.0, 3.0, 0.0))  # 3 m forward: the line is 3 m further back
    (track,) = tracker.tracks()
    np.testing.assert_allclose(track.polyline_xy[[0, -1]], [[-13.0, 0.3], [7.0, 0.3]], atol=1e-9)
    cols = np.flatnonzero(tracker.valid_maps()[0].any(axis=0))
    assert abs(cols.min() - 28) <= 1 and abs(cols.max() - 61) <= 1  # 33..66 shifted by 5 cells


def test_unmatched_tracks_end_and_their_maps_are_removed():
    tracker = HistoryMapTracker(TrackerConfig())
    tracker.step(np.eye(4), frame([LINE, LINE + [0, 6.0]], [1, 1], [0.9, 0.9]))
    assert len(tracker) == 2 and len(tracker.maps) == 2
    ids = tracker.step(np.eye(4), frame([LINE + [0, 6.0]], [1], [0.9]))
    assert ids.tolist() == [1]
    assert tracker.track_ids.tolist() == [1] and len(tracker.maps) == 1


def test_an_empty_frame_ends_every_track():
    tracker = HistoryMapTracker(TrackerConfig())
    tracker.step(np.eye(4), frame([LINE], [1], [0.9]))
    assert tracker.step(np.eye(4), frame([], [], [])).tolist() == []
    assert len(tracker) == 0
    assert tracker.step(np.eye(4), frame([LINE], [1], [0.9])).tolist() == [1]
