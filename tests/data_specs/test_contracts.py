"""The Parquet contracts: every validator names file, column and first bad row; tables round-trip."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely

import data_specs.frames as frames_spec
import data_specs.global_map as global_map_spec
import data_specs.gt_instances as gt_spec
import data_specs.predictions as predictions_spec
import data_specs.scene_report as report_spec
from data_specs.common import (
    ContractError, points_to_arrow, points_to_list, points_to_numpy, poses_to_arrow, poses_to_numpy, read_table,
    write_table,
)


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


def make_frames(n: int = 3, scene: str = "log-a") -> pa.Table:
    poses = np.stack([_pose(2.0 * i, 0.1 * i) for i in range(n)])
    camera = {"name": "ring_front_center", "image_path": "sensor/x.jpg", "width": 8, "height": 4,
              "intrinsics": [1.0, 0, 4, 0, 1, 2, 0, 0, 1], "cam2ego": list(np.eye(4).ravel()), "timestamp_ns": 5}
    return pa.table({
        "dataset": ["av2"] * n, "scene_id": [scene] * n, "frame_index": pa.array(range(n), pa.int32()),
        "timestamp_ns": pa.array([100 * (i + 1) for i in range(n)], pa.int64()),
        "sample_token": [f"t{i}" for i in range(n)], "location": ["PIT"] * n,
        "local2global": poses_to_arrow(poses), "ego2global": poses_to_arrow(poses),
        "cameras": pa.array([[camera]] * n, type=pa.list_(frames_spec.CAMERA_TYPE)),
    })


LINES = [np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 2.0]]),
         np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0]])]


def make_gt(frame_index=(0, 0, 1), class_id=(1, 2, 0), lines=LINES) -> pa.Table:
    n = len(frame_index)
    return pa.table({
        "dataset": ["av2"] * n, "scene_id": ["log-a"] * n, "frame_index": pa.array(frame_index, pa.int32()),
        "class_id": pa.array(class_id, pa.int8()), "points": points_to_arrow(list(lines)),
        "gt_track_id": pa.array([None] * n, pa.int64()),
    })


def make_predictions(class_id=(1, 2, 0), score=(0.9, 0.5, 0.3)) -> pa.Table:
    n = len(class_id)
    return pa.table({
        "dataset": ["av2"] * n, "scene_id": ["log-a"] * n, "frame_index": pa.array([0, 1, 1], pa.int32()),
        "class_id": pa.array(class_id, pa.int8()), "score": pa.array(score, pa.float32()),
        "track_id": pa.array([3, None, 4], pa.int64()), "points": points_to_arrow(LINES),
    })


def make_global_map(class_id=(1, 0)) -> pa.Table:
    geometries = [shapely.LineString([(0, 0), (5, 0)]), shapely.Polygon([(0, 0), (2, 0), (2, 2), (0, 2)])]
    table = pa.table({
        "dataset": ["av2", "av2"], "scene_id": ["log-a", "log-a"], "instance_id": pa.array([0, 1], pa.int64()),
        "class_id": pa.array(class_id, pa.int8()), "score": pa.array([0.8, 0.7], pa.float32()),
        "n_frames": pa.array([3, 2], pa.int32()), "first_frame": pa.array([0, 1], pa.int32()),
        "last_frame": pa.array([2, 2], pa.int32()), "geometry": pa.array(shapely.to_wkb(geometries), pa.binary()),
    })
    geo = global_map_spec.geo_metadata("AV2 city frame of PIT", ["LineString", "Polygon"], [0, 0, 5, 2])
    return table.replace_schema_metadata(geo)


def make_report() -> pa.Table:
    row = {name: None for name in report_spec.SCHEMA.names}
    row.update({"dataset": "av2", "split": "val", "scene_id": "log-a", "n_frames": 3, "predictor": "simulate",
                "mAP": 0.5, "n_gt_div": 4, "seconds_extract": 0.25})
    return pa.Table.from_pylist([row], schema=report_spec.SCHEMA)


SPECS = {
    "frames": (frames_spec, make_frames),
    "gt_instances": (gt_spec, make_gt),
    "predictions": (predictions_spec, make_predictions),
    "global_map": (global_map_spec, make_global_map),
    "scene_report": (report_spec, make_report),
}


def _replace(table: pa.Table, column: str, values: pa.Array) -> pa.Table:
    return table.set_column(table.schema.get_field_index(column), column, values)


def _expect(table_or_path, spec, *, source: str, column: str, row: int | None, words: str) -> ContractError:
    with pytest.raises(ContractError) as caught:
        spec.validate(table_or_path)
    error = caught.value
    assert (error.source, error.column, error.row) == (source, column, row), str(error)
    message = str(error)
    assert source in message and column in message and words in message
    if row is not None:
        assert f"row {row}" in message
    return error


# ------------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("name", list(SPECS))
def test_valid_table_round_trips_through_write_and_read(tmp_path, name):
    spec, make = SPECS[name]
    table = spec.validate(make())
    path = write_table(table, tmp_path / f"{name}.parquet", validate=spec.validate)
    back = read_table(path, validate=spec.validate)
    assert back.equals(table)
    assert back.schema.metadata[f"histrackmap.{name}.version".encode()] == str(spec.VERSION).encode()
    assert [p.name for p in tmp_path.iterdir()] == [f"{name}.parquet"]  # no temporary left behind


def test_round_trip_keeps_points_and_poses_exactly(tmp_path):
    path = write_table(make_gt(), tmp_path / "gt.parquet", validate=gt_spec.validate)
    lines = points_to_list(read_table(path).column("points"))
    for got, want in zip(lines, LINES, strict=True):
        np.testing.assert_array_equal(got, want)
    flat, offsets = points_to_numpy(read_table(path).column("points"))
    assert offsets.tolist() == [0, 2, 5, 9] and flat.shape == (9, 2)
    path = write_table(make_frames(), tmp_path / "frames.parquet", validate=frames_spec.validate)
    poses = poses_to_numpy(read_table(path).column("local2global"))
    np.testing.assert_array_equal(poses[2], _pose(4.0, 0.2))


def test_validate_casts_compatible_types_to_the_schema():
    table = _replace(make_gt(), "frame_index", pa.array([0, 0, 1], pa.int64()))
    conformed = gt_spec.validate(table)
    assert conformed.schema.field("frame_index").type == pa.int32()


def test_write_table_refuses_an_invalid_table_and_writes_nothing(tmp_path):
    bad = _replace(make_gt(), "class_id", pa.array([1, 7, 0], pa.int8()))
    target = tmp_path / "gt.parquet"
    with pytest.raises(ContractError, match="unknown class id"):
        write_table(bad, target, validate=gt_spec.validate)
    assert list(tmp_path.iterdir()) == []


def test_read_table_of_a_missing_file_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.parquet"):
        read_table(tmp_path / "nope.parquet")


# ------------------------------------------------------------------------------------------------
# each failure names file, column and row


def test_wrong_type_names_file_and_column(tmp_path):
    table = _replace(make_frames(), "frame_index", pa.array(["0", "1", "2"]))
    path = tmp_path / "frames.parquet"
    pq.write_table(table, path)
    _expect(path, frames_spec, source=str(path), column="frame_index", row=None, words="expected int32")


def test_wrong_nested_type_is_refused(tmp_path):
    flat_points = pa.array([[0.0, 0.0, 1.0, 0.0]] * 3, pa.list_(pa.float64()))
    path = tmp_path / "gt.parquet"
    pq.write_table(_replace(make_gt(), "points", flat_points), path)
    _expect(path, gt_spec, source=str(path), column="points", row=None, words="expected list")


def test_missing_column_is_named(tmp_path):
    path = tmp_path / "predictions.parquet"
    pq.write_table(make_predictions().drop_columns(["score"]), path)
    _expect(path, predictions_spec, source=str(path), column="score", row=None, words="missing column")


def test_nan_pose_names_row(tmp_path):
    poses = np.stack([_pose(0.0), _pose(1.0), _pose(2.0)])
    poses[2, 0, 3] = np.nan
    path = tmp_path / "frames.parquet"
    pq.write_table(_replace(make_frames(), "ego2global", poses_to_arrow(poses)), path)
    _expect(path, frames_spec, source=str(path), column="ego2global", row=2, words="NaN")


def test_non_rigid_pose_is_refused(tmp_path):
    poses = np.stack([_pose(0.0), _pose(1.0), _pose(2.0)])
    poses[1, :3, :3] *= 2.0  # a scale, not a rotation
    path = tmp_path / "frames.parquet"
    pq.write_table(_replace(make_frames(), "local2global", poses_to_arrow(poses)), path)
    _expect(path, frames_spec, source=str(path), column="local2global", row=1, words="not a rigid transform")


def test_fewer_than_two_points_names_row(tmp_path):
    lines = [LINES[0], LINES[1], np.array([[3.0, 3.0]])]
    path = tmp_path / "gt.parquet"
    pq.write_table(make_gt(lines=lines), path)
    _expect(path, gt_spec, source=str(path), column="points", row=2, words="fewer than 2 points")


def test_non_finite_point_names_row(tmp_path):
    lines = [LINES[0], np.array([[0.0, 1.0], [np.inf, 1.0], [2.0, 2.0]]), LINES[2]]
    path = tmp_path / "predictions.parquet"
    pq.write_table(_replace(make_predictions(), "points", points_to_arrow(lines)), path)
    _expect(path, predictions_spec, source=str(path), column="points", row=1, words="non-finite")


@pytest.mark.parametrize("name", ["gt_instances", "predictions", "global_map"])
def test_unknown_class_id_names_row(tmp_path, name):
    spec, make = SPECS[name]
    table = make()
    classes = table.column("class_id").to_pylist()
    classes[-1] = 3
    table = _replace(table, "class_id", pa.array(classes, pa.int8()))
    path = tmp_path / f"{name}.parquet"
    pq.write_table(table, path)
    _expect(path, spec, source=str(path), column="class_id", row=len(classes) - 1, words="unknown class id")


def test_frames_frame_index_must_increase(tmp_path):
    path = tmp_path / "frames.parquet"
    pq.write_table(_replace(make_frames(), "frame_index", pa.array([0, 2, 1], pa.int32())), path)
    _expect(path, frames_spec, source=str(path), column="frame_index", row=2, words="not increasing")
    pq.write_table(_replace(make_frames(), "frame_index", pa.array([0, 1, 1], pa.int32())), path)
    _expect(path, frames_spec, source=str(path), column="frame_index", row=2, words="not increasing")


def test_gt_frame_index_may_repeat_but_not_decrease(tmp_path):
    assert gt_spec.validate(make_gt(frame_index=(0, 0, 1))).num_rows == 3
    path = tmp_path / "gt.parquet"
    pq.write_table(make_gt(frame_index=(0, 1, 0)), path)
    _expect(path, gt_spec, source=str(path), column="frame_index", row=2, words="decreasing")


def test_frame_index_restarts_per_scene():
    table = pa.concat_tables([make_frames(2, "log-a"), make_frames(2, "log-b")])
    assert frames_spec.validate(table).num_rows == 4


def test_timestamps_must_increase_within_a_scene():
    table = _replace(make_frames(), "timestamp_ns", pa.array([100, 300, 200], pa.int64()))
    with pytest.raises(ContractError) as caught:
        frames_spec.validate(table, source="scene log-a frames.parquet")
    assert (caught.value.column, caught.value.row) == ("timestamp_ns", 2)
    assert str(caught.value).startswith("scene log-a frames.parquet: frames.timestamp_ns, row 2")
    assert "not increasing within the scene (scene log-a)" in str(caught.value)
    repeated = _replace(make_frames(), "timestamp_ns", pa.array([100, 200, 200], pa.int64()))
    with pytest.raises(ContractError) as caught:
        frames_spec.validate(repeated)
    assert (caught.value.column, caught.value.row) == ("timestamp_ns", 2)
    other_scene = pa.concat_tables([make_frames(2, "log-a"), make_frames(2, "log-b")])  # restarts per scene
    assert frames_spec.validate(other_scene).num_rows == 4


def test_null_and_unknown_dataset_are_refused():
    nulls = _replace(make_predictions(), "score", pa.array([0.9, None, 0.3], pa.float32()))
    with pytest.raises(ContractError, match=r"predictions.score, row 1: null value"):
        predictions_spec.validate(nulls)
    nan_score = _replace(make_predictions(), "score", pa.array([0.9, 0.5, np.nan], pa.float32()))
    with pytest.raises(ContractError, match=r"predictions.score, row 2: non-finite score"):
        predictions_spec.validate(nan_score)
    wrong = _replace(make_gt(), "dataset", pa.array(["av2", "kitti", "av2"]))
    with pytest.raises(ContractError, match=r"gt_instances.dataset, row 1: unknown dataset"):
        gt_spec.validate(wrong)


def test_global_map_checks_geo_metadata_and_geometry_types(tmp_path):
    path = tmp_path / "global_map.parquet"
    pq.write_table(make_global_map().replace_schema_metadata({}), path)
    _expect(path, global_map_spec, source=str(path), column="geometry", row=None, words="'geo' metadata")
    pq.write_table(make_global_map(class_id=(0, 0)), path)  # a LineString labelled ped crossing
    _expect(path, global_map_spec, source=str(path), column="geometry", row=0, words="geometry type")
    table = make_global_map()
    broken = _replace(table, "geometry", pa.array([b"\x01\x02", table.column("geometry")[1].as_py()], pa.binary()))
    pq.write_table(broken, path)
    _expect(path, global_map_spec, source=str(path), column="geometry", row=None, words="invalid WKB")
    geo = json.loads(global_map_spec.validate(make_global_map()).schema.metadata[b"geo"])
    assert geo["version"] == "1.1.0" and geo["columns"]["geometry"]["crs"] is None


def test_scene_report_requires_predictor():
    table = make_report()
    table = _replace(table, "predictor", pa.array([None], pa.string()))
    with pytest.raises(ContractError, match=r"scene_report.predictor, row 0: null value"):
        report_spec.validate(table)


def test_unreadable_parquet_is_a_contract_error(tmp_path):
    path = tmp_path / "frames.parquet"
    path.write_bytes(b"PAR1 not really")
    _expect(path, frames_spec, source=str(path), column="*", row=None, words="unreadable Parquet")
