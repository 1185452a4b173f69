"""`track_scene`: run the history-map tracker over one scene's `predictions` table."""

from __future__ import annotations

import logging
import zlib

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from data_specs import predictions as predictions_spec
from data_specs.common import points_to_numpy, poses_to_numpy
from histrackmap.tracking.config import TrackerConfig
from histrackmap.tracking.tracker import NO_TRACK, FramePredictions, HistoryMapTracker, range_index

log = logging.getLogger(__name__)


def scene_seed(seed: int, scene_id: str) -> list[int]:
    """Generator seed for one scene: the config seed and a stable hash of the scene id."""
    return [int(seed), zlib.crc32(scene_id.encode("utf-8"))]


def track_scene(frames: pa.Table, predictions: pa.Table, config: TrackerConfig) -> pa.Table:
    """Assign track ids to one scene's predictions with the history-map tracker.

    `frames` and `predictions` follow data_specs (one scene). Rows with a non-null `track_id` keep it
    (the track follows the model's id); the others get the tracker's ids, which start above the
    largest model id in the table. Rows without a model id and with a score under
    `config.input_score_min` never reach the tracker (they neither start, continue nor end a track).
    Rows that belong to no track are kept with a null `track_id` (`config.keep_untracked`, default)
    or dropped. Row order is kept. Raises ValueError naming the scene when the tables do not fit
    together.
    """
    frames = _sorted_frames(frames)
    predictions = predictions_spec.validate(predictions)
    scene_id = _scene_id(frames, predictions)
    if len(predictions) == 0:
        return predictions

    frame_index = predictions.column("frame_index").to_numpy().astype(np.int64)
    frame_numbers = frames.column("frame_index").to_numpy().astype(np.int64)
    unknown = np.setdiff1d(np.unique(frame_index), frame_numbers)
    if len(unknown):
        raise ValueError(f"scene {scene_id}: predictions.frame_index {int(unknown[0])} is not a frame of the scene "
                         f"({len(unknown)} unknown frame indices)")
    poses = poses_to_numpy(frames.column("local2global"))
    flat, offsets = points_to_numpy(predictions.column("points"))
    class_ids = predictions.column("class_id").to_numpy().astype(np.int8)
    scores = predictions.column("score").to_numpy().astype(np.float32)
    model_ids = pc.fill_null(predictions.column("track_id"), NO_TRACK).to_numpy().astype(np.int64)
    id_floor = int(model_ids.max()) + 1 if (model_ids != NO_TRACK).any() else 0
    fed = (model_ids != NO_TRACK) | (scores >= np.float32(config.input_score_min))

    tracker = HistoryMapTracker(config, rng_seed=scene_seed(config.seed, scene_id), id_floor=id_floor)
    fed_rows = np.flatnonzero(fed)
    order = fed_rows[np.argsort(frame_index[fed_rows], kind="stable")]
    sorted_frames = frame_index[order]
    starts = np.searchsorted(sorted_frames, frame_numbers, side="left")
    stops = np.searchsorted(sorted_frames, frame_numbers, side="right")
    assigned = np.full(len(predictions), NO_TRACK, dtype=np.int64)
    for pose, start, stop in zip(poses, starts, stops):
        rows = order[start:stop]
        assigned[rows] = tracker.step(pose, _frame_predictions(flat, offsets, rows, class_ids, scores, model_ids))

    has_track = assigned != NO_TRACK
    track_column = pa.array(assigned, type=pa.int64(), mask=~has_track)
    out = predictions.set_column(predictions.schema.get_field_index("track_id"),
                                 predictions.schema.field("track_id"), track_column)
    if not config.keep_untracked:
        out = out.filter(pa.array(has_track))
    log.debug("scene %s: %d predictions (%d under score %.2f not tracked), %d tracks, %d rows without a track (%s)",
              scene_id, len(predictions), int((~fed).sum()), config.input_score_min,
              len(np.unique(assigned[has_track])), int((~has_track).sum()),
              "kept" if config.keep_untracked else "dropped")
    return out


def _frame_predictions(flat: np.ndarray, offsets: np.ndarray, rows: np.ndarray, class_ids: np.ndarray,
                       scores: np.ndarray, model_ids: np.ndarray) -> FramePredictions:
    if len(rows) and np.all(np.diff(rows) == 1):  # contiguous rows: slice, no copy of points
        first, last = int(rows[0]), int(rows[-1])
        frame_flat = flat[offsets[first]:offsets[last + 1]]
        frame_offsets = offsets[first:last + 2] - offsets[first]
    else:
        counts = offsets[rows + 1] - offsets[rows]
        frame_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        frame_flat = flat[range_index(offsets[rows], counts)]
    return FramePredictions(frame_flat, frame_offsets, class_ids[rows], scores[rows], model_ids[rows])


def _sorted_frames(frames: pa.Table) -> pa.Table:
    if len(frames) == 0:
        raise ValueError("track_scene: the frames table is empty")
    for column in ("scene_id", "frame_index", "local2global"):
        if column not in frames.column_names:
            raise ValueError(f"track_scene: frames has no column {column!r}")
    return frames.sort_by("frame_index")


def _scene_id(frames: pa.Table, predictions: pa.Table) -> str:
    scenes = pc.unique(frames.column("scene_id")).to_pylist()
    if len(scenes) != 1:
        raise ValueError(f"track_scene works on one scene; frames hold {len(scenes)}: {scenes[:3]}")
    scene_id = str(scenes[0])
    if len(predictions):
        other = set(pc.unique(predictions.column("scene_id")).to_pylist()) - {scene_id}
        if other:
            raise ValueError(f"track_scene: predictions of scene(s) {sorted(other)[:3]} given with frames of {scene_id}")
    return scene_id
