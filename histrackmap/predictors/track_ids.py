"""Track ids for a scene's predictions that come without them (the `predict` stage resolves ids).

Rules (data_specs.predictions: a null `track_id` is an untracked detection; every row is kept):
- the source's own ids always win: when any row carries a track id, the table is kept as given
  (rows without one stay untracked detections), whatever tracker is chosen;
- otherwise `tracker` assigns them:
  - `"maptracker"` (default for replayed files): as MapTracker's `tools/tracking/prepare_pred_tracks.py`
    does for its C-mAP (`histrackmap.metrics.track_ids.assign_prediction_track_ids`): the rows with
    score > 0.4 are matched over the previous 5 frames; the others stay untracked. C-mAP and
    G-mAP then score exactly the tracks MapTracker's tool would score, and the metrics CLI
    (which derives the same ids on the same rows) gives the same numbers;
  - `"history-map"`: our instance-level history-map tracker (`histrackmap.tracking.track_scene`),
    which sees only the rows at or above its thresholds (`TrackerConfig.min_score`); the others are
    kept as untracked detections;
  - None: ids stay null (no tracks: C-mAP 0, empty global map).
"""

from __future__ import annotations

import dataclasses

import pyarrow as pa

from histrackmap.tracking import TrackerConfig
from histrackmap.types import Roi

MAPTRACKER = "maptracker"
HISTORY_MAP = "history-map"
TRACKERS = (MAPTRACKER, HISTORY_MAP)
FROM_SOURCE = "source"
UNTRACKED = "none"


def check_tracker(tracker: str | None) -> None:
    if tracker is not None and tracker not in TRACKERS:
        raise ValueError(f"unknown tracker {tracker!r} (known: {', '.join(TRACKERS)})")


def resolve_track_ids(frames: pa.Table, predictions: pa.Table, tracker: str | None, *, roi: Roi,
                      history_map: TrackerConfig | None = None) -> tuple[pa.Table, str]:
    """`(predictions with ids resolved, how)`; `how` is "source", "maptracker", "history-map" or "none".

    Every row is kept and keeps its order. `roi`: MapTracker's matching canvas; `history_map`: the
    history-map tracker's settings (defaults when None; untracked rows are always kept).
    """
    check_tracker(tracker)
    track = predictions.column("track_id")
    if predictions.num_rows and track.null_count < predictions.num_rows:
        return predictions, FROM_SOURCE
    if tracker is None or predictions.num_rows == 0:
        return predictions, UNTRACKED if tracker is None else tracker
    if tracker == MAPTRACKER:
        from histrackmap.metrics.track_ids import assign_prediction_track_ids  # scipy, PIL: only when needed

        tracked = assign_prediction_track_ids(frames, predictions, roi)
    else:
        from histrackmap.tracking import track_scene

        config = dataclasses.replace(history_map or TrackerConfig(), keep_untracked=True)
        tracked = track_scene(frames, predictions, config)
    if tracked.num_rows != predictions.num_rows:
        raise RuntimeError(f"the {tracker} tracker changed the number of rows ({predictions.num_rows} -> "
                           f"{tracked.num_rows})")
    return tracked, tracker
