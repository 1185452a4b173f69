"""`gt_instances`: one row per ground-truth map element per keyframe (docs/data.md)."""

from __future__ import annotations

import pyarrow as pa

from data_specs.common import (
    POINT_TYPE, TableLike, check_class_ids, check_columns, check_dataset_names, check_frame_index,
    check_not_null, check_points, conform, load_for_validation, with_version,
)

NAME = "gt_instances"
VERSION = 1

SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("scene_id", pa.string()),
    ("frame_index", pa.int32()),
    ("class_id", pa.int8()),
    ("points", POINT_TYPE),  # local frame of the keyframe, metres, as extracted (not simplified)
    pa.field("gt_track_id", pa.int64(), nullable=True),  # null until the gt_tracks stage
]), NAME, VERSION)


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    """Check the contract; return the table cast to `SCHEMA`. Raises `ContractError`."""
    table, source = load_for_validation(table_or_path, source)
    check_columns(table, SCHEMA, NAME, source)
    table = conform(table, SCHEMA)
    check_not_null(table, ["dataset", "scene_id", "frame_index", "class_id", "points"], NAME, source)
    check_dataset_names(table, NAME, source)
    check_frame_index(table, NAME, source, strictly=False)
    check_class_ids(table, NAME, source)
    check_points(table, "points", NAME, source)
    return table


def empty() -> pa.Table:
    return SCHEMA.empty_table()
