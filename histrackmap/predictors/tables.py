"""Building `predictions` (and minimal `frames`) tables from arrays, shared by the predictors."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from data_specs import predictions as predictions_spec
from data_specs.common import points_to_arrow
from histrackmap.datasets.base import frames_table as base_frames_table


def predictions_table(
    dataset: str,
    scene_id: str,
    frame_index: NDArray[np.integer] | Sequence[int],
    class_ids: NDArray[np.integer] | Sequence[int],
    scores: NDArray[np.floating] | Sequence[float],
    polylines: Sequence[NDArray[np.float64]],
    track_ids: NDArray[np.integer] | Sequence[int | None] | pa.Array | None = None,
) -> pa.Table:
    """A `predictions` table (validated). `track_ids` may be None (all null) or hold None / ints
    (a pyarrow array: nulls as its validity says)."""
    count = len(polylines)
    if track_ids is None:
        track_column = pa.nulls(count, type=pa.int64())
    elif isinstance(track_ids, pa.Array):
        track_column = track_ids.cast(pa.int64())
    else:
        track_column = pa.array(list(track_ids) if not isinstance(track_ids, np.ndarray) else track_ids,
                                type=pa.int64())
    table = pa.table({
        "dataset": pa.array([dataset] * count, type=pa.string()),
        "scene_id": pa.array([scene_id] * count, type=pa.string()),
        "frame_index": pa.array(np.asarray(frame_index, dtype=np.int32)),
        "class_id": pa.array(np.asarray(class_ids, dtype=np.int8)),
        "score": pa.array(np.asarray(scores, dtype=np.float32)),
        "track_id": track_column,
        "points": points_to_arrow(list(polylines)),
    })
    return predictions_spec.validate(table.cast(predictions_spec.SCHEMA))


def frames_table(
    dataset: str,
    scene_id: str,
    local2global: NDArray[np.float64],
    *,
    ego2global: NDArray[np.float64] | None = None,
    timestamps_ns: NDArray[np.int64] | None = None,
    sample_tokens: Sequence[str] | None = None,
    location: str = "unknown",
) -> pa.Table:
    """A `frames` table with no cameras, e.g. for driving the tracker or a simulator in tests.

    Defaults: ego2global = local2global, timestamps 0.5 s apart, tokens `<scene_id>_<index>`.
    """
    local2global = np.asarray(local2global, dtype=np.float64).reshape(-1, 4, 4)
    count = len(local2global)
    ego2global = local2global if ego2global is None else np.asarray(ego2global, dtype=np.float64).reshape(-1, 4, 4)
    if timestamps_ns is None:
        timestamps_ns = np.arange(count, dtype=np.int64) * 500_000_000
    tokens = [f"{scene_id}_{i}" for i in range(count)] if sample_tokens is None else list(sample_tokens)
    return base_frames_table(dataset, scene_id, location, timestamps_ns, tokens, local2global, ego2global,
                             [[] for _ in range(count)])
