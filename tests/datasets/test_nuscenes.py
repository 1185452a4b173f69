"""nuScenes extraction on a dataroot written by our writer, loaded by the real devkit.

World (numbers used below): a straight road from (100, 100) at heading 30 deg, 300 m long, four
3.5 m lanes (t in [-7, 7], t to the road's left), road divider at t = 0, lane dividers at
t = +-3.5, a crossing for s in [200, 204] across the whole road.
- scene-0103: ego at t = +1.75, s = 100 + 5 k (10 m/s, 2 Hz), z = 0.3 m, 30 keyframes.
- scene-0061: ego at t = -1.75 driving the other way from s = 250, s = 250 - 5 k, 10 keyframes.
- scene-0499: 2 keyframes; MapTracker skips it.
LIDAR_TOP (level rig): 0.94 m ahead of the ego origin, 1.84 m up, yaw exactly -90 deg.
In the local frame (x forward, y left, centred on the LiDAR) both scenes see the road divider at
y = -1.75, lane dividers at y = +1.75 and -5.25, road edges at y = +5.25 and -8.75.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from data_specs.common import points_to_list, poses_to_numpy
from data_specs.splits import nuscenes_newsplit
from histrackmap.datasets import api
from histrackmap.datasets import nuscenes as nusc_extract
from histrackmap.datasets.base import DatasetError, ExtractConfig, SceneInfo
from histrackmap.synthetic.nuscenes_straight_road import StraightRoad, straight_road_dataset
from histrackmap.synthetic.nuscenes_writer import CameraRig, write_nuscenes_dataroot
from histrackmap.types import ROI_100X50

ROAD = StraightRoad()  # the defaults are the world described above
COS30, SIN30 = math.cos(math.radians(30)), math.sin(math.radians(30))
T0_US = 1_533_000_000_000_000


def _ego_xy(s: float, t: float) -> np.ndarray:
    return np.array([100 + s * COS30 - t * SIN30, 100 + s * SIN30 + t * COS30])


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scenes = (
        ROAD.scene("scene-0103", start_s_m=100, lane_t_m=1.75, speed_mps=10, n_keyframes=30,
                   start_timestamp_us=T0_US, ego_z_m=0.3),
        ROAD.scene("scene-0061", start_s_m=250, lane_t_m=-1.75, speed_mps=-10, n_keyframes=10,
                   start_timestamp_us=T0_US + 100_000_000),
        ROAD.scene("scene-0499", start_s_m=100, lane_t_m=1.75, speed_mps=10, n_keyframes=2,
                   start_timestamp_us=T0_US + 200_000_000),
    )
    return write_nuscenes_dataroot(tmp_path_factory.mktemp("nusc") / "nuscenes", straight_road_dataset(ROAD, scenes))


@pytest.fixture(scope="module")
def scene_0103(dataroot: Path):
    (info,) = nusc_extract.list_scenes(dataroot, "mini_val")
    return nusc_extract.extract_scene(dataroot, info, "mini_val")


def _instances(extracted, frame: int, class_id: int) -> list[np.ndarray]:
    gt = extracted.gt_instances
    points = points_to_list(gt.column("points"))
    frames = gt.column("frame_index").to_numpy()
    classes = gt.column("class_id").to_numpy()
    return [points[i] for i in np.flatnonzero((frames == frame) & (classes == class_id))]


def _frames_with(extracted, class_id: int) -> list[int]:
    gt = extracted.gt_instances
    frames = gt.column("frame_index").to_numpy()[gt.column("class_id").to_numpy() == class_id]
    return sorted(set(frames.tolist()))


def _shoelace(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))


def test_list_scenes_official_and_new_splits(dataroot):
    names = {split: [s.scene_id for s in nusc_extract.list_scenes(dataroot, split)]
             for split in ("mini_val", "mini_train", "val", "train", "newsplit_train", "newsplit_val")}
    assert names["mini_val"] == ["scene-0103"] and names["val"] == ["scene-0103"]
    # scene-0499 is in the official train list but MapTracker skips it
    assert names["mini_train"] == ["scene-0061"] and names["train"] == ["scene-0061"]
    newsplit = nuscenes_newsplit()
    assert names["newsplit_train"] == sorted(n for n in ("scene-0061", "scene-0103") if n in newsplit["train"])
    assert names["newsplit_val"] == sorted(n for n in ("scene-0061", "scene-0103") if n in newsplit["val"])
    (info,) = api.list_scenes("nuscenes", dataroot, "mini_val")
    assert (info.location, info.n_frames) == ("singapore-onenorth", 30)
    # the files it reads, relative to the dataroot (the pipeline fingerprints them)
    assert len(info.files) == 14 and all((dataroot / f).is_file() for f in info.files)
    assert {"maps/expansion/singapore-onenorth.json", "v1.0-mini/sample_data.json"} <= set(info.files)


def test_local_frame_is_lidar_centred_with_ego_rotation_and_z(scene_0103):
    frames = scene_0103.frames
    assert frames.num_rows == 30
    assert frames.column("timestamp_ns").to_pylist() == [(T0_US + 500_000 * k) * 1000 for k in range(30)]
    local2global = poses_to_numpy(frames.column("local2global"))
    ego2global = poses_to_numpy(frames.column("ego2global"))
    yaw = np.array([[COS30, -SIN30, 0], [SIN30, COS30, 0], [0, 0, 1]])
    for k in (0, 14, 29):
        ego = _ego_xy(100 + 5 * k, 1.75)
        np.testing.assert_allclose(ego2global[k, :3, 3], [*ego, 0.3], atol=1e-9)
        # the LiDAR's x, y (0.94 m ahead along the heading), the ego's z (not the LiDAR's 2.14 m)
        np.testing.assert_allclose(local2global[k, :3, 3], [*(ego + 0.94 * np.array([COS30, SIN30])), 0.3], atol=1e-9)
        np.testing.assert_allclose(local2global[k, :3, :3], yaw, atol=1e-12)
        np.testing.assert_allclose(ego2global[k, :3, :3], yaw, atol=1e-12)
    assert set(frames.column("location").to_pylist()) == {"singapore-onenorth"}
    assert set(scene_0103.gt_instances.column("scene_id").to_pylist()) == {"scene-0103"}
    assert scene_0103.gt_instances.column("gt_track_id").null_count == scene_0103.gt_instances.num_rows


def test_dividers_at_hand_worked_offsets(scene_0103):
    for k in range(30):
        dividers = _instances(scene_0103, k, 1)
        # road_divider first, then the lane dividers at t = -3.5 and t = +3.5 (map order)
        assert len(dividers) == 3
        for line, y in zip(dividers, (-1.75, -5.25, 1.75)):
            np.testing.assert_allclose(line, [[-30.0, y], [30.0, y]], atol=1e-9)


def test_boundaries_are_the_road_edges_clockwise(scene_0103):
    for k in (0, 14, 29):
        left, right = _instances(scene_0103, k, 2)
        # clockwise exterior: the left edge runs forward, the right edge backward, cut at +-29.8
        np.testing.assert_allclose(left, [[-29.8, 5.25], [29.8, 5.25]], atol=1e-9)
        np.testing.assert_allclose(right, [[29.8, -8.75], [-29.8, -8.75]], atol=1e-9)


def test_crossing_enters_the_roi_at_keyframe_14(scene_0103):
    # near edge at s = 200 reaches x = 30 once 200 - (100 + 5 k + 0.94) <= 30, i.e. k >= 13.8;
    # far edge s = 204 leaves x = -30 after 204 - (100 + 5 k + 0.94) < -30, i.e. k > 26.6
    assert _frames_with(scene_0103, 0) == list(range(14, 27))
    (entering,) = _instances(scene_0103, 14, 0)
    np.testing.assert_allclose(entering[0], entering[-1])
    assert _shoelace(entering) == pytest.approx(0.94 * 14.0, abs=1e-9)  # counter-clockwise, 0.94 m x 14 m
    np.testing.assert_allclose(entering.min(axis=0), [200 - 170.94, -8.75], atol=1e-9)
    np.testing.assert_allclose(entering.max(axis=0), [30.0, 5.25], atol=1e-9)
    (middle,) = _instances(scene_0103, 20, 0)
    np.testing.assert_allclose(middle.min(axis=0), [200 - 200.94, -8.75], atol=1e-9)
    np.testing.assert_allclose(middle.max(axis=0), [204 - 200.94, 5.25], atol=1e-9)
    assert _shoelace(middle) == pytest.approx(4.0 * 14.0, abs=1e-9)


def test_local_points_map_onto_the_global_lines(scene_0103):
    local2global = poses_to_numpy(scene_0103.frames.column("local2global"))
    for k in (3, 17):
        for line, t in zip(_instances(scene_0103, k, 1), (0.0, -3.5, 3.5)):
            xy = line @ local2global[k, :2, :2].T + local2global[k, :2, 3]
            # offset from the road's reference line along its left normal is the divider's t
            normal = np.array([-SIN30, COS30])
            np.testing.assert_allclose((xy - np.array([100.0, 100.0])) @ normal, t, atol=1e-9)


def test_opposite_direction_scene(dataroot):
    (info,) = nusc_extract.list_scenes(dataroot, "mini_train")
    extracted = api.extract_scene("nuscenes", dataroot, info, "mini_train")
    # the lines run from s = 0 to 300, which is backwards for this ego
    for line, y in zip(_instances(extracted, 0, 1), (-1.75, 1.75, -5.25)):
        np.testing.assert_allclose(line, [[30.0, y], [-30.0, y]], atol=1e-9)
    # the LiDAR is at s = 250 - 5 k - 0.94: the crossing's near edge s = 204 is within 30 m from k = 4
    assert _frames_with(extracted, 0) == list(range(4, 10))
    (entering,) = _instances(extracted, 4, 0)
    assert entering[:, 0].min() == pytest.approx(229.06 - 204.0, abs=1e-9)
    local2global = poses_to_numpy(extracted.frames.column("local2global"))
    np.testing.assert_allclose(local2global[0, :2, 3], _ego_xy(250 - 0.94, -1.75), atol=1e-9)
    assert math.degrees(math.atan2(local2global[0, 1, 0], local2global[0, 0, 0])) == pytest.approx(-150.0)


def test_roi_100x50(dataroot):
    (info,) = nusc_extract.list_scenes(dataroot, "mini_val")
    extracted = nusc_extract.extract_scene(dataroot, info, "mini_val", ExtractConfig(roi=ROI_100X50))
    np.testing.assert_allclose(_instances(extracted, 0, 1)[0], [[-50.0, -1.75], [50.0, -1.75]], atol=1e-9)
    np.testing.assert_allclose(_instances(extracted, 0, 2)[0], [[-49.8, 5.25], [49.8, 5.25]], atol=1e-9)
    # 200 - (100 + 5 k + 0.94) <= 50 from k = 9.8
    assert _frames_with(extracted, 0)[0] == 10


def test_cameras_of_each_frame(dataroot, scene_0103):
    rig = straight_road_dataset(ROAD, ()).rig
    cameras = scene_0103.frames.column("cameras")[5].as_py()
    assert [c["name"] for c in cameras] == ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                                            "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    for camera in cameras:
        spec = rig.camera(camera["name"])
        assert (dataroot / camera["image_path"]).is_file() and not Path(camera["image_path"]).is_absolute()
        assert camera["image_path"].startswith(f"samples/{camera['name']}/")
        assert (camera["width"], camera["height"]) == (160, 90)
        np.testing.assert_allclose(camera["intrinsics"], spec.intrinsics)
        np.testing.assert_allclose(np.reshape(camera["cam2ego"], (4, 4)), spec.ego_SE3_camera, atol=1e-12)
        assert camera["timestamp_ns"] == (T0_US + 5 * 500_000) * 1000


def test_tilted_lidar_sets_the_patch_rotation(tmp_path):
    """A real LIDAR_TOP calibration (yaw about -89.88 deg, slight tilt): the map is rotated by the
    LiDAR's yaw while local2global keeps the ego's rotation."""
    rig = CameraRig.nuscenes_default(32, 18)
    scene = ROAD.scene("scene-0916", start_s_m=120, lane_t_m=1.75, speed_mps=10, n_keyframes=3, start_timestamp_us=T0_US)
    root = write_nuscenes_dataroot(tmp_path / "root", straight_road_dataset(ROAD, (scene,), rig=rig))
    (info,) = nusc_extract.list_scenes(root, "mini_val")
    extracted = nusc_extract.extract_scene(root, info, "mini_val")
    lidar_x_axis = Quaternion(rig.lidar.rotation_wxyz).rotate([1.0, 0.0, 0.0])
    lidar_yaw_offset = math.atan2(lidar_x_axis[1], lidar_x_axis[0])  # about -89.88 deg
    assert math.degrees(lidar_yaw_offset) == pytest.approx(-89.88, abs=0.01)
    local2global = poses_to_numpy(extracted.frames.column("local2global"))
    ego = _ego_xy(120, 1.75)
    lever = np.array(rig.lidar.translation_m[:2])  # the ego is level: only the planar lever arm matters
    np.testing.assert_allclose(local2global[0, :2, 3], ego + np.array([[COS30, -SIN30], [SIN30, COS30]]) @ lever,
                               atol=1e-9)
    assert math.atan2(local2global[0, 1, 0], local2global[0, 0, 0]) == pytest.approx(math.radians(30), abs=1e-12)
    # the local x axis is the LiDAR's y axis: the road appears turned by -(offset + 90 deg)
    road_divider = _instances(extracted, 0, 1)[0]
    direction = road_divider[-1] - road_divider[0]
    assert math.atan2(direction[1], direction[0]) == pytest.approx(-(lidar_yaw_offset + math.pi / 2), abs=1e-9)


# ---- bad input ---------------------------------------------------------------------------------

@pytest.fixture()
def copy_root(dataroot: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(dataroot, tmp_path / "nuscenes"))


def _info(root: Path, name: str) -> SceneInfo:
    return next(s for s in nusc_extract.list_scenes(root, "train" if name == "scene-0061" else "val") if s.scene_id == name)


def test_truncated_table_names_the_file(copy_root):
    info = _info(copy_root, "scene-0103")
    table = copy_root / "v1.0-mini" / "sample_data.json"
    table.write_text(table.read_text()[:1000])
    with pytest.raises(DatasetError, match=r"sample_data\.json.*truncated or invalid JSON"):
        nusc_extract.list_scenes(copy_root, "val")
    with pytest.raises(DatasetError, match=r"sample_data\.json, scene scene-0103: truncated") as caught:
        nusc_extract.extract_scene(copy_root, info, "val")
    assert caught.value.scene_id == "scene-0103"


def test_nan_ego_pose_fails_only_its_scene(copy_root):
    info_0103, info_0061 = _info(copy_root, "scene-0103"), _info(copy_root, "scene-0061")
    nusc_extract.extract_scene(copy_root, info_0103, "val")  # loads and caches the good tables
    path = copy_root / "v1.0-mini" / "ego_pose.json"
    poses = json.loads(path.read_text())
    sample_data = json.loads((copy_root / "v1.0-mini" / "sample_data.json").read_text())
    lidar_5 = next(sd for sd in sample_data
                   if sd["timestamp"] == T0_US + 5 * 500_000 and sd["filename"].startswith("samples/LIDAR_TOP/"))
    next(p for p in poses if p["token"] == lidar_5["ego_pose_token"])["translation"][0] = float("nan")
    path.write_text(json.dumps(poses, indent=0))
    with pytest.raises(DatasetError) as caught:
        nusc_extract.extract_scene(copy_root, info_0103, "val")
    assert (caught.value.path, caught.value.scene_id, caught.value.field_name) == (
        str(copy_root / "v1.0-mini" / "ego_pose.json"), "scene-0103", "ego_pose.translation")
    assert "not 3 finite numbers" in str(caught.value)
    assert nusc_extract.extract_scene(copy_root, info_0061, "train").frames.num_rows == 10


def test_missing_map_expansion(copy_root):
    info = _info(copy_root, "scene-0103")
    expansion = copy_root / "maps" / "expansion" / "singapore-onenorth.json"
    expansion.unlink()
    with pytest.raises(DatasetError, match=r"singapore-onenorth\.json, scene scene-0103, field log\.location: "
                                           r"map expansion file of location 'singapore-onenorth' missing"):
        nusc_extract.extract_scene(copy_root, info, "val")


def test_scene_without_keyframes(copy_root):
    info = _info(copy_root, "scene-0061")
    path = copy_root / "v1.0-mini" / "scene.json"
    scenes = json.loads(path.read_text())
    next(s for s in scenes if s["name"] == "scene-0061")["first_sample_token"] = ""
    path.write_text(json.dumps(scenes, indent=0))
    with pytest.raises(DatasetError, match=r"scene scene-0061, field scene\.first_sample_token: scene has no keyframes"):
        nusc_extract.extract_scene(copy_root, info, "train")


def test_unknown_split_missing_root_unknown_scene(dataroot, tmp_path):
    with pytest.raises(DatasetError, match=r"unknown nuscenes split 'minival' \(known: train, val, mini_train"):
        nusc_extract.list_scenes(dataroot, "minival")
    with pytest.raises(DatasetError, match="unknown nuscenes split 'test'"):
        api.list_scenes("nuscenes", dataroot, "test")
    with pytest.raises(DatasetError, match="does not exist"):
        nusc_extract.list_scenes(tmp_path / "absent", "val")
    with pytest.raises(DatasetError, match=r"no nuScenes table folder"):
        nusc_extract.list_scenes(tmp_path, "val")
    ghost = SceneInfo("nuscenes", "scene-0001", "singapore-onenorth", 40)
    with pytest.raises(DatasetError, match=r"scene\.json, scene scene-0001, field scene\.name: scene not in"):
        nusc_extract.extract_scene(dataroot, ghost, "train")
    skipped = SceneInfo("nuscenes", "scene-0499", "singapore-onenorth", 2)
    with pytest.raises(DatasetError, match="scene scene-0499: scene is skipped"):
        nusc_extract.extract_scene(dataroot, skipped, "train")
