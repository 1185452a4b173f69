"""Poses and calibration are checked when read: a zero AV2 quaternion, a nuScenes rotation that is
not a unit quaternion and non-finite camera intrinsics each fail the scene with an error naming the
file, the scene and the field (pyquaternion would normalise a non-unit rotation silently, av2's
reader would divide by a zero norm)."""

from __future__ import annotations

import json
import math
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


def _annotate(root: Path, target: Path) -> Path:
    """A copy of the dataroot with one annotated car 8 m beside the ego at every keyframe (the writer
    makes none), as the devkit reads them: category, instance and sample_annotation records."""
    copy = Path(shutil.copytree(root, target))
    tables = copy / "v1.0-mini"
    load = lambda name: json.loads((tables / f"{name}.json").read_text())  # noqa: E731
    samples, sample_data, ego_poses = load("sample"), load("sample_data"), load("ego_pose")
    pose_of = {p["token"]: p for p in ego_poses}
    lidar = {sd["sample_token"]: pose_of[sd["ego_pose_token"]] for sd in sample_data
             if sd["is_key_frame"] and sd["filename"].startswith("samples/LIDAR_TOP/")}
    category = {"token": "c" * 32, "name": "vehicle.car", "description": "a car"}
    instance = {"token": "i" * 32, "category_token": category["token"], "nbr_annotations": len(samples),
                "first_annotation_token": "", "last_annotation_token": ""}
    annotations = []
    for k, sample in enumerate(samples):
        x, y, z = lidar[sample["token"]]["translation"]
        annotations.append({"token": f"{k:032d}", "sample_token": sample["token"], "instance_token": instance["token"],
                            "visibility_token": "4", "attribute_tokens": [], "translation": [x, y + 8.0, z],
                            "size": [1.9, 4.5, 1.6], "rotation": [1.0, 0.0, 0.0, 0.0], "prev": "", "next": "",
                            "num_lidar_pts": 120, "num_radar_pts": 3})
    for name, rows in (("category", load("category") + [category]), ("instance", [instance]),
                       ("sample_annotation", annotations)):
        (tables / f"{name}.json").write_text(json.dumps(rows))
    return copy


def test_poses_moved_along_the_road_away_from_the_scene_s_annotations_are_refused(nusc_root, tmp_path):
    annotated = _annotate(nusc_root, tmp_path / "annotated")
    assert extract_nuscenes(annotated).frames.num_rows == 4  # the ego 8 m from its annotated car: accepted
    heading = math.radians(30.0)  # the road's: 80 m on, the poses still drive the road (and see its GT)

    def move(records: list[dict]) -> dict:
        for record in records:
            record["translation"][0] += 80.0 * math.cos(heading)
            record["translation"][1] += 80.0 * math.sin(heading)
        return records[0]

    root, _ = edit_table(annotated, tmp_path / "moved", "ego_pose", move)
    with pytest.raises(DatasetError) as caught:
        extract_nuscenes(root)
    error = caught.value
    assert (error.path, error.scene_id, error.field_name) == (str(root / "v1.0-mini" / "ego_pose.json"), "scene-0103",
                                                              "ego_pose.translation")
    # the car is 8 m along +y (90 deg), the poses 80 m on at 30 deg: sqrt(80^2 + 8^2 - 2 * 80 * 8 cos 60 deg) = 76.3 m
    assert "the ego lies 76.3 m (median over 4 annotated keyframes; 4 farther than 50 m)" in str(error)


def test_av2_poses_off_the_log_s_own_map_are_refused(av2_dataroot, tmp_path):
    from histrackmap.datasets import av2

    source = av2_dataroot / "sensor" / "val" / LOG_ID
    log = Path(shutil.copytree(source, tmp_path / "sensor" / "val" / LOG_ID))
    for path in [log, *log.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)  # the shared data is read-only
    (scene,) = av2.list_scenes(tmp_path, "val")
    assert av2.extract_scene(tmp_path, scene, "val").frames.num_rows > 0  # the log drives its own drivable area
    poses = log / "city_SE3_egovehicle.feather"
    table = feather.read_table(poses)
    table = table.set_column(table.schema.get_field_index("tx_m"), "tx_m",
                             pa.array(table.column("tx_m").to_numpy() + 400.0))  # 400 m east: off the log's map
    feather.write_feather(table, poses)
    with pytest.raises(DatasetError) as caught:
        av2.extract_scene(tmp_path, scene, "val")
    error = caught.value
    assert (error.path, error.scene_id, error.field_name) == (str(poses), LOG_ID, "city_SE3_egovehicle")
    assert "keyframes lie off the log map's drivable area" in str(error)
