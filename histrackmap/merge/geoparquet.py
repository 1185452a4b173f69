"""`global_map` as GeoParquet 1.1.0: atomic writer, validating reader, shapely conversion.

The `geo` metadata (data_specs.global_map.geo_metadata) says `"crs": null` (a local metric frame,
no geographic CRS), names the frame, and carries the table's bbox and geometry types.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from numpy.typing import NDArray

from data_specs import global_map
from data_specs.common import ContractError, read_table, write_table

_GEOMETRY_TYPE_NAMES = {1: "LineString", 3: "Polygon"}


def to_shapely(table: pa.Table) -> NDArray[np.object_]:
    """The `geometry` column as an array of shapely geometries (LineString / Polygon)."""
    wkb = table.column("geometry").to_numpy(zero_copy_only=False)
    if len(wkb) == 0:
        return np.empty(0, dtype=object)
    return shapely.from_wkb(wkb)


def with_geo_metadata(table: pa.Table, frame_name: str) -> pa.Table:
    """`table` with its GeoParquet `geo` key (bbox and geometry types computed from the rows)."""
    geometries = to_shapely(table)
    types = [_GEOMETRY_TYPE_NAMES.get(int(k), "Unknown") for k in shapely.get_type_id(geometries)] if len(geometries) else []
    bbox = None
    if len(geometries):
        bounds = shapely.bounds(geometries)
        bbox = [float(bounds[:, 0].min()), float(bounds[:, 1].min()), float(bounds[:, 2].max()), float(bounds[:, 3].max())]
    metadata = {**(table.schema.metadata or {}), **global_map.geo_metadata(frame_name, types, bbox)}
    return table.replace_schema_metadata(metadata)


def geo_of(table: pa.Table) -> dict:
    """The parsed `geo` metadata of a table (ContractError when it has none)."""
    raw = (table.schema.metadata or {}).get(b"geo")
    if raw is None:
        raise ContractError(global_map.NAME, None, "geometry", None, "missing GeoParquet 'geo' metadata")
    return json.loads(raw)


def write_global_map(table: pa.Table, path: str | os.PathLike, frame_name: str) -> Path:
    """Validate and write `table` as GeoParquet 1.1.0, atomically; the frame is named `frame_name`."""
    if not frame_name:
        raise ValueError(f"{path}: frame_name must name the scene's global frame")
    table = with_geo_metadata(global_map.validate(with_geo_metadata(table, frame_name), source=str(path)), frame_name)
    return write_table(table, path)


def read_global_map(path: str | os.PathLike) -> pa.Table:
    """Read and validate a global_map GeoParquet file; checks the metadata against the rows too."""
    table = read_table(path, validate=global_map.validate)
    geo = geo_of(table)
    column = geo["columns"]["geometry"]
    if column.get("encoding") != "WKB" or "crs" not in column or column["crs"] is not None:
        raise ContractError(global_map.NAME, str(path), "geometry", None,
                            "'geo' metadata must say encoding WKB and crs null (local metric frame)")
    recomputed = geo_of(with_geo_metadata(table, geo.get("frame", "")))["columns"]["geometry"]
    if sorted(column.get("geometry_types", [])) != recomputed["geometry_types"]:
        raise ContractError(global_map.NAME, str(path), "geometry", None,
                            f"'geo' geometry_types {column.get('geometry_types')} do not match the rows "
                            f"({recomputed['geometry_types']})")
    bbox = column.get("bbox")
    if "bbox" in recomputed and (bbox is None or len(bbox) != 4 or not np.allclose(bbox, recomputed["bbox"], atol=1e-6)):
        raise ContractError(global_map.NAME, str(path), "geometry", None,
                            f"'geo' bbox {column.get('bbox')} does not match the rows ({recomputed['bbox']})")
    return table


def frame_name_of(table: pa.Table) -> str:
    """The global frame named in a global_map table's `geo` metadata."""
    return str(geo_of(table).get("frame", ""))
