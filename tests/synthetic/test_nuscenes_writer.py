"""The nuScenes writer's output loads in the real devkit with the values that went in."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from nuscenes.map_expansion import arcline_path_utils
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion

from histrackmap.synthetic.nuscenes_straight_road import StraightRoad, level_lidar_rig, straight_road_dataset
from histrackmap.synthetic.nuscenes_writer import (
    CAMERA_CHANNELS, TABLE_NAMES, CameraImageRequest, CameraRig, EgoPose, MapPolygon, NuScenesDatasetSpec,
    NuScenesMapGeometry, NuScenesSceneSpec, NuScenesSweep, write_nuscenes_dataroot,
)

ROAD = StraightRoad(origin_xy=(50.0, 40.0), heading_rad=math.radians(30.0), length_m=200.0, crossing_s_m=(120.0,))
T0_US = 1_533_000_000_000_000  # 2018-07-31


def _scene(name: str = "scene-0103", n: int = 4, t0_us: int = T0_US) -> NuScenesSceneSpec:
    base = ROAD.scene(name, start_s_m=60.0, lane_t_m=1.75, speed_mps=10.0, n_keyframes=n, start_timestamp_us=t0_us)
    # a LiDAR sweep between keyframes 1 and 2, a CAM_FRONT sweep after the last keyframe
    mid = base.keyframes[1]
    lidar_sweep = NuScenesSweep("LIDAR_TOP", EgoPose(mid.timestamp_us + 250_000, mid.translation_m, mid.rotation_wxyz))
    last = base.keyframes[-1]
    cam_sweep = NuScenesSweep("CAM_FRONT", EgoPose(last.timestamp_us + 80_000, last.translation_m, last.rotation_wxyz))
    # each camera exposes 10 ms * its index after the LiDAR
    cameras = tuple(tuple(EgoPose(k.timestamp_us + 10_000 * (c + 1), k.translation_m, k.rotation_wxyz)
                          for c in range(len(CAMERA_CHANNELS))) for k in base.keyframes)
    return NuScenesSceneSpec(name, base.keyframes, camera_egos=cameras, sweeps=(lidar_sweep, cam_sweep),
                             description="writer test")


def _colour(request: CameraImageRequest) -> np.ndarray:
    """A flat image whose colour encodes the camera and keyframe."""
    c = CAMERA_CHANNELS.index(request.camera.channel)
    value = (40 * c + 10, 20 * max(request.keyframe_index, 0) + 30, 200 if request.is_key_frame else 100)
    return np.broadcast_to(np.array(value, dtype=np.uint8), (request.camera.height, request.camera.width, 3)).copy()


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, NuScenesDatasetSpec]:
    spec = straight_road_dataset(ROAD, (_scene(),))
    root = write_nuscenes_dataroot(tmp_path_factory.mktemp("nusc") / "root", spec, image_source=_colour)
    return root, spec


@pytest.fixture(scope="module")
def nusc(written: tuple[Path, NuScenesDatasetSpec]) -> NuScenes:
    return NuScenes("v1.0-mini", str(written[0]), verbose=False)


def test_all_thirteen_tables_are_json_lists(written):
    root, _ = written
    names = sorted(p.stem for p in (root / "v1.0-mini").glob("*.json"))
    assert names == sorted(TABLE_NAMES)
    assert len(names) == 13
    for name in names:
        assert isinstance(json.loads((root / "v1.0-mini" / f"{name}.json").read_text()), list)


def test_devkit_tables_and_chains(nusc):
    assert len(nusc.scene) == 1 and len(nusc.sample) == 4
    # 7 channels x 4 keyframes + 2 sweeps; one ego pose per sample_data as in the real data
    assert len(nusc.sample_data) == 30
    assert len(nusc.ego_pose) == 30
    assert len(nusc.sensor) == 7 and len(nusc.calibrated_sensor) == 7
    assert len(nusc.category) == 23 and len(nusc.attribute) == 8 and len(nusc.visibility) == 4
    scene = nusc.scene[0]
    assert scene["name"] == "scene-0103" and scene["nbr_samples"] == 4
    tokens, token = [], scene["first_sample_token"]
    while token:
        tokens.append(token)
        token = nusc.get("sample", token)["next"]
    assert tokens[-1] == scene["last_sample_token"] and len(tokens) == 4
    stamps = [nusc.get("sample", t)["timestamp"] for t in tokens]
    assert stamps == [T0_US + 500_000 * k for k in range(4)]
    log = nusc.get("log", scene["log_token"])
    assert log["location"] == "singapore-onenorth" and log["vehicle"] == "n015"
    assert log["logfile"].startswith("n015-2018-07-31-") and log["logfile"].endswith("+0800")
    for sample in nusc.sample:
        assert sorted(sample["data"]) == sorted((*CAMERA_CHANNELS, "LIDAR_TOP"))


def test_sweeps_and_camera_times(nusc):
    sample0 = nusc.sample[0]
    lidar = nusc.get("sample_data", sample0["data"]["LIDAR_TOP"])
    assert lidar["timestamp"] == T0_US and lidar["is_key_frame"]
    chain = [lidar]
    while chain[-1]["next"]:
        chain.append(nusc.get("sample_data", chain[-1]["next"]))
    assert [sd["is_key_frame"] for sd in chain] == [True, True, False, True, True]
    sweep = chain[2]
    assert sweep["timestamp"] == T0_US + 750_000
    assert sweep["filename"].startswith("sweeps/LIDAR_TOP/") and sweep["filename"].endswith(".pcd.bin")
    # a sweep belongs to the keyframe that follows it
    assert nusc.get("sample", sweep["sample_token"])["timestamp"] == T0_US + 1_000_000
    # the CAM_FRONT sweep after the last keyframe belongs to the last sample
    front = [sd for sd in nusc.sample_data if sd["channel"] == "CAM_FRONT" and not sd["is_key_frame"]]
    assert len(front) == 1 and front[0]["sample_token"] == nusc.scene[0]["last_sample_token"]
    for c, channel in enumerate(CAMERA_CHANNELS):
        sd = nusc.get("sample_data", sample0["data"][channel])
        assert sd["timestamp"] == T0_US + 10_000 * (c + 1)
        assert nusc.get("ego_pose", sd["ego_pose_token"])["timestamp"] == sd["timestamp"]


def test_calibration_matches_the_rig(nusc):
    rig = level_lidar_rig()
    sample = nusc.sample[0]
    lidar = nusc.get("calibrated_sensor", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["calibrated_sensor_token"])
    assert lidar["translation"] == [0.94, 0.0, 1.84] and lidar["camera_intrinsic"] == []
    assert Quaternion(lidar["rotation"]).yaw_pitch_roll[0] == pytest.approx(-math.pi / 2, abs=1e-12)
    front_sd = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
    front = nusc.get("calibrated_sensor", front_sd["calibrated_sensor_token"])
    assert (front_sd["width"], front_sd["height"]) == (160, 90)
    # 1266.4 px focal length at 1600 px width, scaled to 160 px; principal point at the centre
    np.testing.assert_allclose(front["camera_intrinsic"], [[126.64, 0, 80.0], [0, 126.64, 45.0], [0, 0, 1]])
    # the front camera looks along ego x: its optical axis (camera z) is ego x, image right is ego -y
    rotation = Quaternion(front["rotation"]).rotation_matrix
    np.testing.assert_allclose(rotation[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rotation[:, 0], [0, -1, 0], atol=1e-12)
    assert front["translation"] == list(rig.camera("CAM_FRONT").translation_m)
    back = nusc.get("calibrated_sensor", nusc.get("sample_data", sample["data"]["CAM_BACK"])["calibrated_sensor_token"])
    np.testing.assert_allclose(Quaternion(back["rotation"]).rotation_matrix[:, 2], [-1, 0, 0], atol=1e-12)


def test_images_and_lidar_files(written, nusc):
    root, _ = written
    sample = nusc.sample[2]
    for c, channel in enumerate(CAMERA_CHANNELS):
        path = Path(nusc.get_sample_data_path(sample["data"][channel]))
        assert path.is_file() and path.is_relative_to(root / "samples" / channel)
        bgr = cv2.imread(str(path))
        assert bgr.shape == (90, 160, 3)
        # JPEG is lossy: the flat colour comes back within a few levels (RGB written, BGR read)
        np.testing.assert_allclose(bgr.reshape(-1, 3).mean(axis=0), [200, 20 * 2 + 30, 40 * c + 10], atol=3)
    points = np.fromfile(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]), dtype=np.float32).reshape(-1, 5)
    assert points.shape == (64, 5)
    np.testing.assert_allclose(np.hypot(points[:, 0], points[:, 1]), 10.0, rtol=1e-6)
    np.testing.assert_allclose(points[:, 2], -1.84, rtol=1e-6)


def test_map_expansion_loads_with_the_input_geometry(written):
    root, spec = written
    nusc_map = NuScenesMap(str(root), "singapore-onenorth")
    assert nusc_map.version == "1.3"
    assert len(nusc_map.road_segment) == 1 and len(nusc_map.lane) == 4 and len(nusc_map.ped_crossing) == 1
    assert len(nusc_map.road_divider) == 1 and len(nusc_map.lane_divider) == 2 and len(nusc_map.drivable_area) == 1
    crossing = nusc_map.extract_polygon(nusc_map.ped_crossing[0]["polygon_token"])
    assert crossing.area == pytest.approx(4.0 * 14.0)
    assert crossing.equals(ROAD.rectangle(120.0, 124.0, -7.0, 7.0).shapely())
    assert nusc_map.ped_crossing[0]["road_segment_token"] == nusc_map.road_segment[0]["token"]
    divider = nusc_map.extract_line(nusc_map.road_divider[0]["line_token"])
    np.testing.assert_allclose(np.asarray(divider.coords), [[50.0, 40.0], [50 + 200 * math.cos(math.radians(30)),
                                                                          40 + 200 * math.sin(math.radians(30))]])
    segment_types = {s["segment_type"] for d in nusc_map.lane_divider for s in d["lane_divider_segments"]}
    assert segment_types == {"SINGLE_DASHED_WHITE"}
    # centerlines as arcline paths: the devkit discretises them back onto the lane centre
    lane_token = nusc_map.lane[2]["token"]  # t in [0, 3.5]: centre at t = 1.75
    poses = np.array(arcline_path_utils.discretize_lane(nusc_map.get_arcline_path(lane_token), 1.0))
    np.testing.assert_allclose(poses[0, :2], ROAD.to_global(np.array([0.0]), np.array([1.75]))[0], atol=1e-9)
    np.testing.assert_allclose(poses[-1, :2], ROAD.to_global(np.array([200.0]), np.array([1.75]))[0], atol=1e-6)
    np.testing.assert_allclose(poses[:, 2], math.radians(30.0), atol=1e-9)
    ego = spec.scenes[0].keyframes[0].translation_m
    assert nusc_map.get_closest_lane(ego[0], ego[1]) == lane_token
    assert nusc_map.get_outgoing_lane_ids(lane_token) == []


def test_semantic_prior_marks_the_drivable_area(nusc, written):
    root, _ = written
    record = nusc.map[0]
    assert record["category"] == "semantic_prior" and (root / record["filename"]).is_file()
    assert record["log_tokens"] == [nusc.log[0]["token"]]
    mask = record["mask"]
    # 0.5 m inside and outside the road's left edge (t = 7) and right edge (t = -7), and on the centre
    s = np.full(5, 100.0)
    inside_outside = ROAD.to_global(s, np.array([6.5, 7.5, -6.5, -7.5, 0.0]))
    on = mask.is_on_mask(inside_outside[:, 0], inside_outside[:, 1])
    assert on.tolist() == [True, False, True, False, True]
    # canvas: extent of the geometry plus 20 m, rounded up, at 10 px per metre
    x_max = 50 + 200 * math.cos(math.radians(30)) + 7 * math.sin(math.radians(30))
    y_max = 40 + 200 * math.sin(math.radians(30)) + 7 * math.cos(math.radians(30))
    assert mask.mask().shape == (math.ceil(y_max + 20) * 10, math.ceil(x_max + 20) * 10)


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_spec_same_bytes(written, tmp_path):
    root, spec = written
    again = write_nuscenes_dataroot(tmp_path / "again", spec, image_source=_colour)
    assert _digests(again) == _digests(root)
    other = straight_road_dataset(ROAD, (_scene("scene-0916"),))
    assert _digests(write_nuscenes_dataroot(tmp_path / "other", other, image_source=_colour)) != _digests(root)


def test_images_on_two_processes_give_the_same_bytes(tmp_path):
    spec = straight_road_dataset(ROAD, (_scene("scene-0103", n=3), _scene("scene-0916", n=2, t0_us=T0_US + 10**8)))
    one = write_nuscenes_dataroot(tmp_path / "one", spec, image_source=_colour)
    two = write_nuscenes_dataroot(tmp_path / "two", spec, image_source=_colour, workers=2)
    digests = _digests(one)
    assert sum(name.endswith(".jpg") for name in digests) == 6 * (3 + 2) + 2  # 6 cameras x 5 keyframes + 2 sweeps
    assert _digests(two) == digests


def test_placeholder_images_without_an_image_source(tmp_path):
    spec = straight_road_dataset(ROAD, (ROAD.scene("scene-0061", start_s_m=50, lane_t_m=-1.75, speed_mps=-5,
                                                   n_keyframes=2, start_timestamp_us=T0_US),),
                                 rig=CameraRig.nuscenes_default(48, 27), location="boston-seaport")
    root = write_nuscenes_dataroot(tmp_path / "root", spec)
    nusc = NuScenes("v1.0-mini", str(root), verbose=False)
    assert nusc.log[0]["logfile"].endswith("-0400") and nusc.log[0]["location"] == "boston-seaport"
    image = cv2.imread(nusc.get_sample_data_path(nusc.sample[1]["data"]["CAM_BACK_LEFT"]))
    assert image.shape == (27, 48, 3) and abs(float(image.mean()) - 128) < 2
    assert (root / "maps" / "expansion" / "boston-seaport.json").is_file()


def test_failed_write_leaves_nothing_and_existing_root_needs_overwrite(written, tmp_path):
    _, spec = written

    def broken(request: CameraImageRequest) -> np.ndarray:
        if request.keyframe_index == 2:
            raise RuntimeError("renderer crashed")
        return _colour(request)

    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_nuscenes_dataroot(tmp_path / "root", spec, image_source=broken)
    assert list(tmp_path.iterdir()) == []
    root = write_nuscenes_dataroot(tmp_path / "root", spec)
    with pytest.raises(FileExistsError):
        write_nuscenes_dataroot(root, spec)
    (root / "stale.txt").write_text("from an older write")
    write_nuscenes_dataroot(root, spec, overwrite=True)
    assert not (root / "stale.txt").exists() and (root / "v1.0-mini" / "scene.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["root"]


def test_wrong_image_shape_is_reported(tmp_path, written):
    _, spec = written
    with pytest.raises(ValueError, match=r"CAM_FRONT .*expected uint8 \(90, 160, 3\)"):
        write_nuscenes_dataroot(tmp_path / "root", spec, image_source=lambda r: np.zeros((10, 10, 3), np.uint8))


def test_bad_specs_are_rejected():
    pose = EgoPose.planar(T0_US, 10.0, 10.0, 0.0)
    with pytest.raises(ValueError, match="unit norm"):
        EgoPose(T0_US, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.1))
    with pytest.raises(ValueError, match="non-finite"):
        EgoPose(T0_US, (float("nan"), 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="increase strictly"):
        NuScenesSceneSpec("scene-0103", (pose, pose))
    with pytest.raises(ValueError, match="no keyframes"):
        NuScenesSceneSpec("scene-0103", ())
    with pytest.raises(ValueError, match=">= 0"):
        NuScenesMapGeometry(ped_crossings=(MapPolygon([[-1.0, 0.0], [1.0, 0.0], [1.0, 1.0]]),))
    with pytest.raises(ValueError, match="unknown nuScenes location"):
        NuScenesDatasetSpec("paris", ROAD.geometry(), (NuScenesSceneSpec("scene-0103", (pose,)),))
    with pytest.raises(ValueError, match="exactly once"):
        rig = CameraRig.nuscenes_default(16, 9)
        CameraRig(rig.cameras[:5], rig.lidar)
    with pytest.raises(ValueError, match="scene names must be unique"):
        scene = NuScenesSceneSpec("scene-0103", (pose,))
        NuScenesDatasetSpec("singapore-onenorth", ROAD.geometry(), (scene, scene))
