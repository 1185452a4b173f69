"""Poses and calibration are checked when read: a zero AV2 quaternion, a nuScenes rotation that is
not a unit quaternion and non-finite camera intrinsics each fail the scene with an error naming the
file, the scene and the field (pyquaternion would normalise a non-unit rotation silently, av2's
reader would divide by a zero norm)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest

from histrackmap.datasets import nuscenes as nusc_extract
from histrackmap.datasets.base import DatasetError

LOG_ID = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def edit_table(root: Path, target: Path, table: str, change) -> tuple[Path, dict]:  # noqa: ANN001 - on the records
    """A copy of the dataroot in `target` with `change(records)` applied to `v1.0-mini/<table>.json`;
    returns (copy, the record `change` returned)."""
    copy = Path(shutil.copytree(root, target / "root"))
    path = copy / "v1.0-mini" / f"{table}.json"
    records = json.loads(path.read_text())
    record = change(records)
    path.write_text(json.dumps(records))  # NaN is written as the literal NaN, which json.load reads back
    return copy, record


def extract_nuscenes(root: Path):  # noqa: ANN201 - ExtractedScene
    (info,) = nusc_extract.list_scenes(root, "val")
    return nusc_extract.extract_scene(root, info, "val")


def test_the_clean_dataroot_extracts(nusc_root):
    assert extract_nuscenes(nusc_root).frames.num_rows == 4


def test_a_non_unit_nuscenes_ego_rotation_is_an_error_naming_the_record(nusc_root, tmp_path):
    sample_data = json.loads((nusc_root / "v1.0-mini" / "sample_data.json").read_text())
    lidar_pose = [sd["ego_pose_token"] for sd in sample_data
                  if sd["is_key_frame"] and sd["filename"].startswith("samples/LIDAR_TOP/")][2]  # 3rd keyframe

    def stretch(records: list[dict]) -> dict:
        record = next(r for r in records if r["token"] == lidar_pose)
        record["rotation"] = [1.1 * value for value in record["rotation"]]  # norm 1.1: a scaled quaternion
        return record

    root, record = edit_table(nusc_root, tmp_path, "ego_pose", stretch)
    with pytest.raises(DatasetError) as caught:
        extract_nuscenes(root)
    error = caught.value
    assert (error.path, error.scene_id, error.field_name) == (str(root / "v1.0-mini" / "ego_pose.json"), "scene-0103",
                                                              "ego_pose.rotation")
    assert f"rotation of record {record['token']} is not a unit quaternion (norm 1.100000)" in str(error)


def test_a_non_unit_nuscenes_camera_rotation_is_an_error(nusc_root, tmp_path):
    def stretch(records: list[dict]) -> dict:
        record = next(r for r in records if r["camera_intrinsic"])  # a camera, not the LiDAR
        record["rotation"] = [0.9 * value for value in record["rotation"]]
        return record

    root, record = edit_table(nusc_root, tmp_path, "calibrated_sensor", stretch)
    with pytest.raises(DatasetError) as caught:
        extract_nuscenes(root)
    assert caught.value.field_name == "calibrated_sensor.rotation"
    assert f"rotation of record {record['token']} is not a unit quaternion (norm 0.900000)" in str(caught.value)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_camera_intrinsics_are_an_error_naming_the_camera(nusc_root, tmp_path, bad):
    def poison(records: list[dict]) -> dict:
        record = next(r for r in records if r["camera_intrinsic"])
        record["camera_intrinsic"][0][2] = bad  # the principal point's x
        return record

    root, record = edit_table(nusc_root, tmp_path, "calibrated_sensor", poison)
    with pytest.raises(DatasetError) as caught:
        extract_nuscenes(root)
    error = caught.value
    assert (error.path, error.scene_id, error.field_name) == (
        str(root / "v1.0-mini" / "calibrated_sensor.json"), "scene-0103", "calibrated_sensor.camera_intrinsic")
    assert f"camera_intrinsic of record {record['token']} is not a finite 3x3 matrix" in str(error)


def test_a_zero_av2_quaternion_is_an_error_naming_the_timestamp(av2_dataroot, tmp_path):
    from histrackmap.datasets import av2

    source = av2_dataroot / "sensor" / "val" / LOG_ID
    log = Path(shutil.copytree(source, tmp_path / "sensor" / "val" / LOG_ID))
    for path in [log, *log.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)  # the shared data is read-only
    poses = log / "city_SE3_egovehicle.feather"
    table = feather.read_table(poses)
    timestamps = table.column("timestamp_ns").to_numpy()
    row = int(np.flatnonzero(timestamps % 1000 == 0)[5])  # a LiDAR sweep's pose: a keyframe's
    for column in ("qw", "qx", "qy", "qz"):
        values = table.column(column).to_numpy().copy()
        values[row] = 0.0
        table = table.set_column(table.schema.get_field_index(column), column, pa.array(values))
    feather.write_feather(table, poses)
    (scene,) = av2.list_scenes(tmp_path, "val")
    with pytest.raises(DatasetError) as caught:
        av2.extract_scene(tmp_path, scene, "val")
    error = caught.value
    assert (error.path, error.scene_id, error.field_name) == (str(poses), LOG_ID, "qw")
    assert f"zero quaternion at timestamp {int(timestamps[row])}" in str(error)
