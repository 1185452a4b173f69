"""`predictions`: one row per predicted map element per keyframe (docs/data.md).

Every prediction the source holds is a row (every decoded query of a network, every vector of a
replayed file; no score threshold), so that mAP ranks all of them as each tool's evaluator does.
`track_id` non-null: the row belongs to that track; null: an untracked detection. mAP ranks every
row; C-mAP and the merge (hence G-mAP) use the rows with a track id only.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from data_specs.common import (
    POINT_TYPE, TableLike, check_class_ids, check_columns, check_dataset_names, check_frame_index,
    check_not_null, check_points, check_rows, conform, load_for_validation, with_version,
)

NAME = "predictions"
VERSION = 1

SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("scene_id", pa.string()),
    ("frame_index", pa.int32()),
    ("class_id", pa.int8()),
    ("score", pa.float32()),
    pa.field("track_id", pa.int64(), nullable=True),  # null: an untracked detection
    ("points", POINT_TYPE),  # local frame of the keyframe, metres
]), NAME, VERSION)


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    """Check the contract; return the table cast to `SCHEMA`. Raises `ContractError`."""
    table, source = load_for_validation(table_or_path, source)
    check_columns(table, SCHEMA, NAME, source)
    table = conform(table, SCHEMA)
    check_not_null(table, ["dataset", "scene_id", "frame_index", "class_id", "score", "points"], NAME, source)
    check_dataset_names(table, NAME, source)
    check_frame_index(table, NAME, source, strictly=False)
    check_class_ids(table, NAME, source)
    score = table.column("score").to_numpy()
    check_rows(table, "score", NAME, source, ~np.isfinite(score), "non-finite score")
    check_points(table, "points", NAME, source)
    return table


def empty() -> pa.Table:
    return SCHEMA.empty_table()
