"""`global_gt`: the scene's rasterised global GT (G-mAP's RasterGlobal), one row per GT track,
written by the evaluate stage beside the scene's metrics.

`geometry` is WKB in the scene's global frame: the outlines of the track's mask on the 0.15 m
grid (pixel centres joined, simplified to a pixel): a MultiLineString for dividers and boundaries
(a 1-pixel-wide mask's outline runs along the line and back), a MultiPolygon for ped crossings.
`matched_instance_id` is the global-map element that covered (lines) or took (crossings) this GT
at the `threshold` of the row (G-mAP's middle threshold), null where it is missed.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from data_specs.common import (
    TableLike, check_class_ids, check_columns, check_dataset_names, check_not_null, check_rows, conform,
    load_for_validation, with_version,
)

NAME = "global_gt"
VERSION = 1

SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("scene_id", pa.string()),
    ("gt_track_id", pa.int64()),
    ("class_id", pa.int8()),
    ("n_frames", pa.int32()),  # frames that observe the track
    ("first_frame", pa.int32()),
    ("last_frame", pa.int32()),
    ("area_px", pa.int32()),  # set pixels of the mask
    ("threshold", pa.float64()),  # metres (lines) or IoU (crossings)
    pa.field("matched_instance_id", pa.int64(), nullable=True),
    ("geometry", pa.binary()),  # WKB MultiLineString (lines) or MultiPolygon (crossings)
]), NAME, VERSION)


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    """Check the contract (columns, WKB of the class's type); return the conformed table."""
    import shapely

    table, source = load_for_validation(table_or_path, source)
    check_columns(table, SCHEMA, NAME, source)
    table = conform(table, SCHEMA)
    check_not_null(table, [n for n in SCHEMA.names if n != "matched_instance_id"], NAME, source)
    check_dataset_names(table, NAME, source)
    check_class_ids(table, NAME, source)
    geoms = shapely.from_wkb(table.column("geometry").to_numpy(zero_copy_only=False), on_invalid="ignore")
    kind = shapely.get_type_id(geoms)
    expected = np.where(table.column("class_id").to_numpy() == 0, 6, 5)  # 6 MultiPolygon, 5 MultiLineString
    check_rows(table, "geometry", NAME, source, kind != expected,
               "geometry is not WKB of the class's type (MultiPolygon for ped crossings, MultiLineString otherwise)")
    return table


def empty() -> pa.Table:
    return SCHEMA.empty_table()
