"""global_map GeoParquet: round trip, raw `geo` metadata, atomic writes, tampered files."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely

from data_specs import global_map
from data_specs.common import ContractError
from histrackmap.merge.geoparquet import read_global_map, to_shapely, write_global_map

FRAME = "av2 city frame (PIT)"


def _table() -> pa.Table:
    geometries = [
        shapely.Polygon([(10, 20), (14, 20), (14, 23), (10, 23)]),
        shapely.LineString([(-5, 1), (30, 2.5)]),
        shapely.LineString([(0, -8), (12, -8), (12, 40)]),
    ]
    return pa.table({
        "dataset": ["av2"] * 3, "scene_id": ["log-1"] * 3,
        "instance_id": pa.array([0, 1, 2], pa.int64()), "class_id": pa.array([0, 1, 2], pa.int8()),
        "score": pa.array([0.9, 0.8, 0.7], pa.float32()), "n_frames": pa.array([3, 4, 5], pa.int32()),
        "first_frame": pa.array([0, 1, 2], pa.int32()), "last_frame": pa.array([2, 4, 6], pa.int32()),
        "geometry": pa.array(list(shapely.to_wkb(np.array(geometries, dtype=object))), pa.binary()),
    })


def test_round_trip_keeps_rows_and_geometry(tmp_path):
    path = write_global_map(_table(), tmp_path / "map.parquet", FRAME)
    back = read_global_map(path)
    assert back.drop(["geometry"]).to_pylist() == _table().drop(["geometry"]).to_pylist()
    for expected, actual in zip(to_shapely(_table()), to_shapely(back)):
        assert shapely.equals_exact(expected, actual, tolerance=0.0)


def test_raw_parquet_metadata_is_geoparquet_1_1_0(tmp_path):
    path = write_global_map(_table(), tmp_path / "map.parquet", FRAME)
    raw = pq.read_metadata(path).metadata  # the file's key-value metadata, not through our reader
    geo = json.loads(raw[b"geo"])
    assert geo["version"] == "1.1.0"
    assert geo["primary_column"] == "geometry"
    assert geo["frame"] == FRAME
    column = geo["columns"]["geometry"]
    assert column["encoding"] == "WKB"
    assert "crs" in column and column["crs"] is None  # explicitly null: a local metric frame
    assert column["geometry_types"] == ["LineString", "Polygon"]
    assert column["bbox"] == [-5.0, -8.0, 30.0, 40.0]  # xmin, ymin, xmax, ymax over the three rows
    assert raw[b"histrackmap.global_map.version"] == b"1"


def test_empty_map_round_trips_without_bbox(tmp_path):
    path = write_global_map(global_map.empty(), tmp_path / "empty.parquet", FRAME)
    assert read_global_map(path).num_rows == 0
    column = json.loads(pq.read_metadata(path).metadata[b"geo"])["columns"]["geometry"]
    assert column["geometry_types"] == [] and "bbox" not in column


def test_a_failed_write_leaves_no_file(tmp_path):
    bad = _table().set_column(3, "class_id", pa.array([0, 7, 2], pa.int8()))  # unknown class
    with pytest.raises(ContractError, match="class_id, row 1"):
        write_global_map(bad, tmp_path / "map.parquet", FRAME)
    assert list(tmp_path.iterdir()) == []


def test_wrong_geometry_type_for_the_class_is_rejected(tmp_path):
    table = _table().set_column(3, "class_id", pa.array([1, 1, 2], pa.int8()))  # a polygon labelled divider
    with pytest.raises(ContractError, match="geometry, row 0"):
        write_global_map(table, tmp_path / "map.parquet", FRAME)


def test_reader_rejects_metadata_that_does_not_match_the_rows(tmp_path):
    path = tmp_path / "tampered.parquet"
    table = read_global_map(write_global_map(_table(), tmp_path / "map.parquet", FRAME))
    geo = json.loads(table.schema.metadata[b"geo"])
    geo["columns"]["geometry"]["bbox"] = [0.0, 0.0, 1.0, 1.0]
    pq.write_table(table.replace_schema_metadata({**table.schema.metadata, b"geo": json.dumps(geo).encode()}), path)
    with pytest.raises(ContractError, match="bbox"):
        read_global_map(path)
    geo["columns"]["geometry"]["crs"] = {"id": {"authority": "EPSG", "code": 4326}}
    pq.write_table(table.replace_schema_metadata({**table.schema.metadata, b"geo": json.dumps(geo).encode()}), path)
    with pytest.raises(ContractError, match="crs null"):
        read_global_map(path)


def test_writer_needs_a_frame_name(tmp_path):
    with pytest.raises(ValueError, match="frame_name"):
        write_global_map(_table(), tmp_path / "map.parquet", "")
