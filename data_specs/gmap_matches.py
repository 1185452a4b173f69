"""`gmap_matches`: how G-mAP judged each element of the scene's global map, one row per element,
at G-mAP's middle threshold (`threshold`: metres for lines, IoU for crossings); written by the
evaluate stage.

`status`: `matched` (it covered GT: counted TP), `false_positive` (counted FP), `duplicate` (near
GT that others covered already: counted neither), `unscored` (farther than threshold + tau_valid
from every GT: the unlabelled area, counted neither). `matched_gt_track_ids`: the GT tracks it
covered (lines: possibly several) or took (crossings). `nearest_gt_m`: lines, the smallest directed
cost to a GT (null when none is near); `best_iou`: crossings, the highest IoU with a GT mask.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from data_specs.common import (
    TableLike, check_class_ids, check_columns, check_dataset_names, check_not_null, check_rows, conform,
    load_for_validation, with_version,
)

NAME = "gmap_matches"
VERSION = 1
STATUSES = ("matched", "false_positive", "duplicate", "unscored")

SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("scene_id", pa.string()),
    ("instance_id", pa.int64()),  # global_map.instance_id
    ("class_id", pa.int8()),
    ("score", pa.float32()),
    ("threshold", pa.float64()),
    ("status", pa.string()),
    ("matched_gt_track_ids", pa.list_(pa.int64())),
    pa.field("nearest_gt_m", pa.float64(), nullable=True),
    pa.field("best_iou", pa.float64(), nullable=True),
]), NAME, VERSION)


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    table, source = load_for_validation(table_or_path, source)
    check_columns(table, SCHEMA, NAME, source)
    table = conform(table, SCHEMA)
    check_not_null(table, [n for n in SCHEMA.names if n not in ("nearest_gt_m", "best_iou")], NAME, source)
    check_dataset_names(table, NAME, source)
    check_class_ids(table, NAME, source)
    status = table.column("status").to_numpy(zero_copy_only=False)
    check_rows(table, "status", NAME, source, ~np.isin(status, STATUSES), f"status must be one of {', '.join(STATUSES)}")
    return table


def empty() -> pa.Table:
    return SCHEMA.empty_table()
