"""`frames`: one row per keyframe of a scene (docs/data.md)."""

from __future__ import annotations

import pyarrow as pa

from data_specs.common import (
    POSE_TYPE, TableLike, check_columns, check_dataset_names, check_frame_index, check_increasing_within_scene,
    check_not_null, check_poses, conform, load_for_validation, with_version,
)

NAME = "frames"
VERSION = 1

CAMERA_TYPE = pa.struct([
    ("name", pa.string()),
    ("image_path", pa.string()),  # relative to the dataset root
    ("width", pa.int32()),
    ("height", pa.int32()),
    ("intrinsics", pa.list_(pa.float64(), 9)),  # row-major 3x3
    ("cam2ego", POSE_TYPE),
    ("timestamp_ns", pa.int64()),
])

SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("scene_id", pa.string()),
    ("frame_index", pa.int32()),
    ("timestamp_ns", pa.int64()),
    ("sample_token", pa.string()),
    ("location", pa.string()),
    ("local2global", POSE_TYPE),
    ("ego2global", POSE_TYPE),
    ("cameras", pa.list_(CAMERA_TYPE)),
]), NAME, VERSION)


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    """Check the contract; return the table cast to `SCHEMA`. Raises `ContractError`."""
    table, source = load_for_validation(table_or_path, source)
    check_columns(table, SCHEMA, NAME, source)
    table = conform(table, SCHEMA)
    check_not_null(table, ["dataset", "scene_id", "frame_index", "timestamp_ns", "local2global", "ego2global"],
                   NAME, source)
    check_dataset_names(table, NAME, source)
    check_frame_index(table, NAME, source, strictly=True)
    check_poses(table, "local2global", NAME, source)
    check_poses(table, "ego2global", NAME, source)
    check_increasing_within_scene(table, "timestamp_ns", NAME, source, strictly=True)
    return table


def empty() -> pa.Table:
    return SCHEMA.empty_table()
