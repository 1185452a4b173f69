"""`global_map`: one row per merged map element of a scene, GeoParquet 1.1.0 (docs/data.md).

Geometry is WKB in the scene's global frame (nuScenes map frame, AV2 city frame); there is no
geographic CRS, so the `geo` metadata says `"crs": null` and names the frame in `frame`.
"""

from __future__ import annotations

import json

import pyarrow as pa

from data_specs.common import GEOPARQUET_VERSION, TableLike, check_class_geometry, conform_map_table, with_version

NAME = "global_map"
VERSION = 1

SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("scene_id", pa.string()),
    ("instance_id", pa.int64()),
    ("class_id", pa.int8()),
    ("score", pa.float32()),  # mean over the track's frames
    ("n_frames", pa.int32()),
    ("first_frame", pa.int32()),
    ("last_frame", pa.int32()),
    ("geometry", pa.binary()),  # WKB: LineString (divider, boundary) or Polygon (ped crossing)
]), NAME, VERSION)


def geo_metadata(frame_name: str, geometry_types: list[str], bbox: list[float] | None) -> dict[bytes, bytes]:
    """The GeoParquet `geo` key for a table in a local metric frame named `frame_name`."""
    column: dict[str, object] = {"encoding": "WKB", "geometry_types": sorted(set(geometry_types)), "crs": None}
    if bbox is not None:
        column["bbox"] = bbox
    geo = {"version": GEOPARQUET_VERSION, "primary_column": "geometry", "columns": {"geometry": column},
           "frame": frame_name}
    return {b"geo": json.dumps(geo).encode()}


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    """Check the contract (columns, `geo` metadata, WKB that parses); return the conformed table."""
    conformed, source = conform_map_table(table_or_path, SCHEMA, NAME, source)
    check_class_geometry(conformed, NAME, source)
    return conformed


def empty() -> pa.Table:
    return SCHEMA.empty_table()
