"""Which queries become next frame's track queries in training (MapTracker's
`prepare_track_queries_and_targets`, plugin/models/mapers/MapTracker.py).

After a frame's loss, the last decoder layer's assignment of queries to GT instances decides:

- a **matched** query (detection or track) with score `S >= threshold` (MapTracker: `pos_th = 0.4`) is
  propagated and follows the GT instance it was matched to (its `gt_track_id`); next frame, that
  instance is its target, or "no object" when the instance is gone;
- a matched query with `S < threshold` is dropped: next frame its GT instance is free again and must
  be re-detected by a detection query;
- an **unmatched** query with `S >= threshold` is propagated as a false-positive track whose target
  is "no object" (GT id -1), so that the network learns to end a track;
- an unmatched query below the threshold is dropped;
- an unmatched query that repeats a kept one (`suppression.duplicates`: within `duplicate_m` chamfer
  distance of a matched kept query, or of a higher-scored unmatched one, of its class) is dropped
  too, as inference suppresses it (issue 25): the state trained on is the state the network runs with.

The new state's order is `HisTrackMap.next_state`'s: kept track queries in order, then newborn
detection queries. At inference the paper's own thresholds apply instead (`HisTrackMap.select`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from torch import Tensor

from histrackmap.training.matcher import Match
from histrackmap.model.model import Selection
from histrackmap.model.suppression import duplicates

TRAIN_TRACK_SCORE = 0.4
"""MapTracker's `pos_th`: the score a query needs to be propagated in training."""


@dataclass(frozen=True)
class TrainingTracks:
    """The selection for `next_state` and, per new track in its order, the GT track id it follows."""

    selection: Selection
    gt_track_ids: NDArray[np.int64]  # -1: a false-positive track (target "no object")

    @property
    def num_false_positive(self) -> int:
        return int((self.gt_track_ids < 0).sum())


def training_tracks(assignment: Match, scores: NDArray[np.floating], num_detection: int,
                    target_track_ids: NDArray[np.int64], threshold: float = TRAIN_TRACK_SCORE, *,
                    points_m: Tensor | None = None, class_ids: NDArray[np.integer] | None = None,
                    duplicate_m: float = 0.0) -> TrainingTracks:
    """MapTracker's track-query selection for one frame.

    `assignment`: the last layer's query -> GT pairs (queries indexed detection first, then tracks);
    `scores` (N_q + T,) the queries' scores; `target_track_ids` (G,) the frame's GT track ids (-1 unknown).
    `points_m` (N_q + T, N_p, 2) metres and `class_ids` (N_q + T,): the decoded polylines, for the
    suppression of unmatched duplicates (`duplicate_m` > 0).
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    count = len(scores)
    if not 0 <= num_detection <= count:
        raise ValueError(f"training_tracks: {num_detection} detection queries of {count}")
    follows = np.full(count, -1, dtype=np.int64)
    if len(assignment):
        follows[assignment.query_index] = np.asarray(target_track_ids, dtype=np.int64)[assignment.gt_index]
    keep = scores >= threshold
    if duplicate_m > 0 and points_m is not None and class_ids is not None:
        matched = np.zeros(count, dtype=bool)
        matched[assignment.query_index] = True
        order = np.lexsort((-scores, ~matched))  # matched first, each by score
        repeated = duplicates(points_m, class_ids, order[keep[order]], duplicate_m)
        keep &= ~(repeated & ~matched)
    keep_detection, keep_track = keep[:num_detection], keep[num_detection:]
    gt_ids = np.concatenate([follows[num_detection:][keep_track], follows[:num_detection][keep_detection]])
    return TrainingTracks(Selection(keep_detection=keep_detection, keep_track=keep_track), gt_ids)


__all__ = ["TRAIN_TRACK_SCORE", "TrainingTracks", "training_tracks"]
