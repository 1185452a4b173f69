"""MapTracker's track-query selection in training, on hand-made assignments."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from histrackmap.training.matcher import Match
from histrackmap.training.track_queries import training_tracks


def _match(pairs: list[tuple[int, int]]) -> Match:
    queries = np.array([q for q, _ in pairs], dtype=np.int64)
    gts = np.array([g for _, g in pairs], dtype=np.int64)
    return Match(queries, gts, np.zeros(len(pairs), dtype=np.int64))


def test_matched_low_score_is_dropped_and_unmatched_high_score_is_a_false_positive_track() -> None:
    """4 detection queries + 2 track queries; GT track ids [10, 11, 12].

    query 0 (det) matched GT 0, S 0.9 -> born, follows 10
    query 1 (det) matched GT 1, S 0.3 -> dropped (GT 11 must be re-detected)
    query 2 (det) unmatched,    S 0.6 -> false-positive track (-1)
    query 3 (det) unmatched,    S 0.2 -> dropped
    query 4 (track 0) matched GT 2, S 0.45 -> continues, follows 12
    query 5 (track 1) unmatched,    S 0.7  -> continues as a false positive (-1)
    New state order: kept tracks (4, 5), then newborns (0, 2).
    """
    scores = np.array([0.9, 0.3, 0.6, 0.2, 0.45, 0.7])
    tracks = training_tracks(_match([(0, 0), (1, 1), (4, 2)]), scores, 4, np.array([10, 11, 12]))
    assert tracks.selection.keep_detection.tolist() == [True, False, True, False]
    assert tracks.selection.keep_track.tolist() == [True, True]
    assert tracks.gt_track_ids.tolist() == [12, -1, 10, -1]
    assert tracks.num_false_positive == 2


def test_the_threshold_is_inclusive_and_nothing_is_kept_below_it() -> None:
    scores = np.array([0.4, 0.39999])
    tracks = training_tracks(_match([(0, 0), (1, 1)]), scores, 2, np.array([5, 6]))
    assert tracks.selection.keep_detection.tolist() == [True, False]
    assert tracks.gt_track_ids.tolist() == [5]
    empty = training_tracks(Match.empty(), np.array([0.1, 0.2]), 2, np.zeros(0, dtype=np.int64))
    assert len(empty.gt_track_ids) == 0 and not empty.selection.keep_detection.any()


def test_bad_query_counts_are_refused() -> None:
    with pytest.raises(ValueError, match="detection queries"):
        training_tracks(Match.empty(), np.array([0.5]), 2, np.zeros(0, dtype=np.int64))


def _line(y: float) -> torch.Tensor:
    return torch.stack([torch.linspace(-10.0, 10.0, 5), torch.full((5,), y)], dim=-1)


def test_an_unmatched_query_that_repeats_a_kept_one_is_not_a_false_positive_track() -> None:
    """3 detections + 1 track, one class, 1 m: track (query 3, S 0.8, y 0) matched GT 0 -> continues;
    query 0 (S 0.9, y 0.3: 0.3 m from the track, unmatched) -> dropped, not a false-positive track;
    query 1 (S 0.7, y 6, unmatched) -> false-positive track; query 2 (S 0.6, y 0.2, matched GT 1) ->
    born although it is 0.2 m from the track (matched queries are never suppressed).
    Without the polylines (duplicate_m 0) query 0 is a false-positive track as MapTracker's rule says."""
    import torch

    points = torch.stack([_line(0.3), _line(6.0), _line(0.2), _line(0.0)])
    scores = np.array([0.9, 0.7, 0.6, 0.8])
    match = _match([(3, 0), (2, 1)])
    tracks = training_tracks(match, scores, 3, np.array([10, 11]), points_m=points, class_ids=np.ones(4, dtype=np.int64),
                             duplicate_m=1.0)
    assert tracks.selection.keep_detection.tolist() == [False, True, True]
    assert tracks.selection.keep_track.tolist() == [True]
    assert tracks.gt_track_ids.tolist() == [10, -1, 11]
    plain = training_tracks(match, scores, 3, np.array([10, 11]))
    assert plain.selection.keep_detection.tolist() == [True, True, True]
    assert plain.gt_track_ids.tolist() == [10, -1, -1, 11]
