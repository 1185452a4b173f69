"""Column types, validation helpers and atomic Parquet I/O shared by the table modules."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeAlias

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from histrackmap.fileio import file_mode

POINT_TYPE = pa.list_(pa.list_(pa.float64(), 2))
"""A polyline: list<fixed_size_list<float64, 2>>, local frame, metres."""

POSE_TYPE = pa.list_(pa.float64(), 16)
"""A rigid transform: fixed_size_list<float64, 16>, row-major 4x4."""

KNOWN_DATASETS = ("nuscenes", "av2")
VALID_CLASS_IDS = (0, 1, 2)


class ContractError(ValueError):
    """A table does not satisfy its contract. The message names file, column and row."""

    def __init__(self, table: str, source: str | None, column: str, row: int | None, problem: str):
        self.table = table
        self.source = source
        self.column = column
        self.row = row
        where = f"{source}: " if source else ""
        at_row = f", row {row}" if row is not None else ""
        super().__init__(f"{where}{table}.{column}{at_row}: {problem}")


def metadata_key(table_name: str) -> bytes:
    return f"histrackmap.{table_name}.version".encode()


def with_version(schema: pa.Schema, table_name: str, version: int) -> pa.Schema:
    return schema.with_metadata({metadata_key(table_name): str(version).encode()})


TableLike: TypeAlias = pa.Table | str | os.PathLike[str]


def load_for_validation(table_or_path: TableLike, source: str | None) -> tuple[pa.Table, str | None]:
    if isinstance(table_or_path, pa.Table):
        return table_or_path, source
    path = Path(table_or_path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such Parquet file")
    try:
        return pq.read_table(path), source or str(path)
    except (pa.ArrowInvalid, OSError) as error:
        raise ContractError("parquet", str(path), "*", None, f"unreadable Parquet file ({error})") from error


def check_columns(table: pa.Table, schema: pa.Schema, name: str, source: str | None) -> None:
    """Every schema column present with a castable type (exact type for nested columns)."""
    for field in schema:
        if field.name not in table.column_names:
            raise ContractError(name, source, field.name, None, "missing column")
        actual = table.schema.field(field.name).type
        if actual.equals(field.type):
            continue
        if _castable(actual, field.type):
            continue
        raise ContractError(name, source, field.name, None, f"type {actual}, expected {field.type}")


def _castable(actual: pa.DataType, expected: pa.DataType) -> bool:
    if pa.types.is_integer(expected) and pa.types.is_integer(actual):
        return True
    if pa.types.is_floating(expected) and (pa.types.is_floating(actual) or pa.types.is_integer(actual)):
        return True
    if pa.types.is_string(expected) and pa.types.is_large_string(actual):
        return True
    return False


def first_row(mask: NDArray[np.bool_]) -> int | None:
    bad = np.flatnonzero(mask)
    return int(bad[0]) if len(bad) else None


def check_not_null(table: pa.Table, columns: Sequence[str], name: str, source: str | None) -> None:
    for column in columns:
        col = table.column(column)
        if col.null_count:
            mask = pc.is_null(col).to_numpy(zero_copy_only=False)
            raise ContractError(name, source, column, first_row(mask), "null value")


def check_rows(
    table: pa.Table, column: str, name: str, source: str | None,
    bad_mask: NDArray[np.bool_], problem: str,
) -> None:
    row = first_row(bad_mask)
    if row is not None:
        raise ContractError(name, source, column, row, problem)


def check_dataset_names(table: pa.Table, name: str, source: str | None) -> None:
    values = table.column("dataset").to_numpy(zero_copy_only=False)
    check_rows(table, "dataset", name, source, ~np.isin(values, KNOWN_DATASETS),
               f"unknown dataset (known: {', '.join(KNOWN_DATASETS)})")


def check_class_ids(table: pa.Table, name: str, source: str | None) -> None:
    values = table.column("class_id").to_numpy(zero_copy_only=False)
    check_rows(table, "class_id", name, source, ~np.isin(values, VALID_CLASS_IDS),
               "unknown class id (0 ped_crossing, 1 divider, 2 boundary)")


GEOPARQUET_VERSION = "1.1.0"


def check_geo_metadata(table: pa.Table, name: str, source: str | None) -> bytes:
    """The table's GeoParquet `geo` metadata (GeoParquet `GEOPARQUET_VERSION`, primary column
    `geometry`), as stored; a `ContractError` when it is missing or another version."""
    import json

    metadata = table.schema.metadata or {}
    if b"geo" not in metadata:
        raise ContractError(name, source, "geometry", None, "missing GeoParquet 'geo' metadata")
    geo = json.loads(metadata[b"geo"])
    if geo.get("version") != GEOPARQUET_VERSION or geo.get("primary_column") != "geometry":
        raise ContractError(name, source, "geometry", None, f"'geo' metadata is not GeoParquet {GEOPARQUET_VERSION}")
    return metadata[b"geo"]


def conform_map_table(table_or_path: TableLike, schema: pa.Schema, name: str, source: str | None, *,
                      keep: Callable[[bytes], bool] = lambda key: key == b"geo") -> tuple[pa.Table, str | None]:
    """What every GeoParquet map table's `validate` checks first, in this order: its columns, its `geo`
    metadata (`check_geo_metadata`), no nulls, dataset names, class ids. Returns `(the table conformed to
    schema, source)`: the schema's metadata plus the table's own keys that `keep` names (its `geo`).
    The geometry is the caller's to check (`check_class_geometry`), after its table's own checks."""
    table, source = load_for_validation(table_or_path, source)
    check_columns(table, schema, name, source)
    check_geo_metadata(table, name, source)
    metadata = table.schema.metadata or {}
    conformed = conform(table, schema)
    conformed = conformed.replace_schema_metadata({**(conformed.schema.metadata or {}),
                                                   **{k: v for k, v in metadata.items() if keep(k)}})
    check_not_null(conformed, schema.names, name, source)
    check_dataset_names(conformed, name, source)
    check_class_ids(conformed, name, source)
    return conformed, source


def check_class_geometry(table: pa.Table, name: str, source: str | None) -> tuple[NDArray[np.object_], NDArray[np.int64]]:
    """Parse the WKB `geometry` column and check its type against `class_id` (Polygon for ped
    crossings, LineString otherwise); returns the shapely geometries and their type ids."""
    import shapely

    try:
        geoms = shapely.from_wkb(table.column("geometry").to_numpy(zero_copy_only=False), on_invalid="raise")
    except Exception as error:  # shapely raises GEOSException subclasses
        raise ContractError(name, source, "geometry", None, f"invalid WKB ({error})") from error
    kind = shapely.get_type_id(geoms) if len(geoms) else np.zeros(0, dtype=np.int64)
    class_id = table.column("class_id").to_numpy()
    check_rows(table, "geometry", name, source, kind != np.where(class_id == 0, 3, 1),  # 3 Polygon, 1 LineString
               "geometry type does not match class (Polygon for ped crossings, LineString otherwise)")
    return geoms, kind


def check_points(table: pa.Table, column: str, name: str, source: str | None) -> None:
    """At least 2 finite points per polyline."""
    col = table.column(column).combine_chunks()
    counts = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    check_rows(table, column, name, source, counts < 2, "fewer than 2 points")
    flat = pc.list_flatten(pc.list_flatten(col)).to_numpy(zero_copy_only=False)
    if flat.size and not np.all(np.isfinite(flat)):
        per_row = np.repeat(np.arange(len(counts)), counts * 2)
        row_bad = np.zeros(len(counts), dtype=bool)
        row_bad[per_row[~np.isfinite(flat)]] = True
        check_rows(table, column, name, source, row_bad, "non-finite coordinate")


def check_poses(table: pa.Table, column: str, name: str, source: str | None) -> None:
    """Finite, rigid (orthonormal rotation, last row 0 0 0 1)."""
    matrices = poses_to_numpy(table.column(column))
    finite = np.isfinite(matrices).all(axis=(1, 2))
    check_rows(table, column, name, source, ~finite, "NaN or infinite pose")
    rotation = matrices[:, :3, :3]
    ortho_error = np.abs(np.einsum("nij,nkj->nik", rotation, rotation) - np.eye(3)).max(axis=(1, 2))
    last_row_error = np.abs(matrices[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    check_rows(table, column, name, source, (ortho_error > 1e-6) | (last_row_error > 1e-9),
               "not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")


def check_frame_index(table: pa.Table, name: str, source: str | None, *, strictly: bool) -> None:
    """frame_index >= 0 and, per scene, non-decreasing (strictly increasing when `strictly`)."""
    frame = table.column("frame_index").to_numpy(zero_copy_only=False).astype(np.int64)
    check_rows(table, "frame_index", name, source, frame < 0, "negative frame_index")
    check_increasing_within_scene(table, "frame_index", name, source, strictly=strictly)


def check_increasing_within_scene(table: pa.Table, column: str, name: str, source: str | None, *,
                                  strictly: bool) -> None:
    """Per scene (consecutive rows of one scene_id), `column` non-decreasing (strictly increasing when `strictly`)."""
    values = table.column(column).to_numpy(zero_copy_only=False).astype(np.int64)
    scene = table.column("scene_id").to_numpy(zero_copy_only=False)
    same_scene = scene[1:] == scene[:-1]
    step = np.diff(values)
    bad = same_scene & ((step <= 0) if strictly else (step < 0))
    problem = f"{column} not increasing within the scene" if strictly else f"{column} decreasing within the scene"
    row = first_row(bad)
    if row is not None:
        raise ContractError(name, source, column, row + 1, f"{problem} (scene {scene[row + 1]})")


def poses_to_numpy(column: pa.ChunkedArray | pa.Array) -> NDArray[np.float64]:
    """(N, 4, 4) float64 from a fixed_size_list<float64, 16> column."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if len(array) == 0:
        return np.zeros((0, 4, 4))
    return array.flatten().to_numpy(zero_copy_only=False).reshape(-1, 4, 4).astype(np.float64)


def poses_to_arrow(matrices: NDArray[np.float64]) -> pa.FixedSizeListArray:
    flat = np.ascontiguousarray(np.asarray(matrices, dtype=np.float64).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), 16)


def points_to_numpy(column: pa.ChunkedArray | pa.Array) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Flat (P, 2) points and (N + 1,) offsets from a points column; row i is flat[off[i]:off[i+1]]."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if len(array) == 0:
        return np.zeros((0, 2)), np.zeros(1, dtype=np.int64)
    counts = pc.list_value_length(array).to_numpy(zero_copy_only=False).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    flat = pc.list_flatten(pc.list_flatten(array)).to_numpy(zero_copy_only=False)
    return flat.reshape(-1, 2).astype(np.float64), offsets


def points_to_list(column: pa.ChunkedArray | pa.Array) -> list[NDArray[np.float64]]:
    """One (n_i, 2) array per row (views into one flat buffer)."""
    flat, offsets = points_to_numpy(column)
    return np.split(flat, offsets[1:-1]) if len(offsets) > 1 else []


def points_to_arrow(polylines: Sequence[NDArray[np.float64]]) -> pa.ListArray:
    """A points column from a sequence of (n_i, 2) arrays."""
    if len(polylines) == 0:
        return pa.array([], type=POINT_TYPE)
    counts = np.fromiter((len(p) for p in polylines), dtype=np.int32, count=len(polylines))
    flat = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines], axis=0)
    inner = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), 2)
    offsets = pa.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32))
    return pa.ListArray.from_arrays(offsets, inner, type=POINT_TYPE)


def conform(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """Select and cast the schema's columns, keep the schema's metadata."""
    return table.select(schema.names).cast(schema)


def write_table(table: pa.Table, path: str | os.PathLike, *, validate: Callable[..., pa.Table] | None = None) -> Path:
    """Write Parquet atomically: temporary file beside `path`, fsync, rename. Validates first."""
    path = Path(path)
    if validate is not None:
        table = validate(table, source=str(path))  # write the conformed table: schema types + version
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        pq.write_table(table, tmp_name, compression="zstd")
        with open(tmp_name, "rb") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp_name, file_mode())  # mkstemp makes 0600; give what open() would
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def read_table(path: str | os.PathLike, *, validate: Callable[..., pa.Table] | None = None) -> pa.Table:
    """Read Parquet; with `validate`, check it and return the conformed table."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such Parquet file")
    if validate is not None:
        return validate(path)
    return pq.read_table(path)
