"""The synthetic world as a nuScenes dataroot: the devkit loads it, the nuScenes extractor's ground
truth equals the world's geometry, and the camera images show paint where the dividers are."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from shapely.geometry import Polygon

from histrackmap.datasets import api
from histrackmap.synthetic.config import DriveConfig
from histrackmap.synthetic.elements import DividerKind
from histrackmap.synthetic.route import plan_drive
from histrackmap.synthetic.world_to_nuscenes import CAMERA_OFFSETS_US, map_geometry, scene_spec


@pytest.fixture(scope="module")
def nusc(nuscenes_tiny):
    return NuScenes("v1.0-trainval", str(nuscenes_tiny.root), verbose=False)


def test_devkit_loads_scenes_and_map(nuscenes_tiny, nusc):
    assert sorted(s["name"] for s in nusc.scene) == ["scene-0061", "scene-0103"]
    assert all(s["nbr_samples"] == len(nuscenes_tiny.spec.scenes[0].keyframes) for s in nusc.scene)
    sample = nusc.sample[3]
    for channel, offset in CAMERA_OFFSETS_US.items():
        data = nusc.get("sample_data", sample["data"][channel])
        assert data["timestamp"] - sample["timestamp"] == offset
        assert (nuscenes_tiny.root / data["filename"]).is_file()
    world = nuscenes_tiny.world
    nmap = NuScenesMap(str(nuscenes_tiny.root), "boston-seaport")
    assert len(nmap.lane) == len(world.lanes)
    assert len(nmap.ped_crossing) == len(world.crosswalks)
    assert len(nmap.road_divider) == sum(d.kind == DividerKind.ROAD for d in world.dividers)
    assert len(nmap.lane_divider) == sum(d.kind == DividerKind.LANE for d in world.dividers)
    x, y = world.lanes[0].centerline[len(world.lanes[0].centerline) // 2]
    assert nmap.layers_on_point(x, y)["lane"] != ""


def test_split_lists_see_the_scene_names(nuscenes_tiny):
    assert [s.scene_id for s in api.list_scenes("nuscenes", nuscenes_tiny.root, "train")] == ["scene-0061"]
    assert [s.scene_id for s in api.list_scenes("nuscenes", nuscenes_tiny.root, "val")] == ["scene-0103"]


@pytest.mark.parametrize("split", ["train", "val"])
def test_extracted_ground_truth_is_the_worlds_geometry(nuscenes_tiny, checks, split):
    (scene,) = api.list_scenes("nuscenes", nuscenes_tiny.root, split)
    extracted = api.extract_scene("nuscenes", nuscenes_tiny.root, scene, split)
    frames, gt = extracted.frames.to_pylist(), extracted.gt_instances.to_pylist()
    assert len(frames) == len(nuscenes_tiny.spec.scenes[0].keyframes)
    ego2global = np.array([f["ego2global"] for f in frames]).reshape(-1, 4, 4)
    # docs/data.md: the map is cut along the LiDAR's own yaw, so the truth is computed in that frame
    local2global = checks.lidar_local2global(ego2global, nuscenes_tiny.rig.lidar.ego_SE3_lidar)
    errors = checks.gt_errors(nuscenes_tiny.world, frames, gt, local2global)
    assert errors["frames_with_dividers"] == len(frames)
    for key in ("div_vertex", "div_clip", "div_cover", "bnd_vertex", "bnd_cover"):
        assert errors[key] < 0.05, key  # nuScenes lines are clipped, never simplified
    if split == "val":  # the val drive starts just before a junction
        assert errors["crossings"] > 0
    assert errors["crossings_found"] == errors["crossings"]


def test_images_show_paint_on_the_extracted_dividers(nuscenes_tiny, nusc, checks):
    world = nuscenes_tiny.world
    totals = dict(divider_points=0, divider_hits=0, centre_points=0, centre_asphalt=0, sky_pixels=0, sky_ok=0)
    centres = checks.lane_centres(world)
    for split in ("train", "val"):
        (scene,) = api.list_scenes("nuscenes", nuscenes_tiny.root, split)
        extracted = api.extract_scene("nuscenes", nuscenes_tiny.root, scene, split)
        gt = extracted.gt_instances.to_pylist()
        ego2global = np.array([f["ego2global"] for f in extracted.frames.to_pylist()]).reshape(-1, 4, 4)
        local2global = checks.lidar_local2global(ego2global, nuscenes_tiny.rig.lidar.ego_SE3_lidar)
        for frame in extracted.frames.to_pylist():
            pose = local2global[frame["frame_index"]]
            lines = [np.asarray(g["points"]) for g in gt if g["frame_index"] == frame["frame_index"] and g["class_id"] == 1]
            dense = np.concatenate([_dense(p) for p in lines]) @ pose[:2, :2].T + pose[:2, 3]
            dense = checks.painted(world, dense)
            sample = nusc.get("sample", frame["sample_token"])
            for camera in frame["cameras"]:
                data = nusc.get("sample_data", sample["data"][camera["name"]])
                ego = nusc.get("ego_pose", data["ego_pose_token"])  # the ego at the exposure time
                global_SE3_ego = np.eye(4)
                global_SE3_ego[:3, :3] = _rotation(ego["rotation"])
                global_SE3_ego[:3, 3] = ego["translation"]
                image = cv2.imread(str(nuscenes_tiny.root / camera["image_path"]))[:, :, ::-1]
                result = checks.projection(image, np.array(camera["intrinsics"]).reshape(3, 3),
                                           global_SE3_ego @ np.array(camera["cam2ego"]).reshape(4, 4), dense, centres)
                for key in totals:
                    totals[key] += result[key]
    assert totals["divider_points"] > 300
    assert totals["divider_hits"] >= 0.95 * totals["divider_points"]
    assert totals["centre_asphalt"] >= 0.95 * totals["centre_points"] > 300
    assert totals["sky_ok"] >= 0.99 * totals["sky_pixels"] > 0


def _rotation(q: list[float]) -> np.ndarray:
    from pyquaternion import Quaternion

    return Quaternion(q).rotation_matrix


def _dense(points: np.ndarray, step: float = 0.25) -> np.ndarray:
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    u = np.arange(0.0, arc[-1], step)
    return np.stack([np.interp(u, arc, points[:, 0]), np.interp(u, arc, points[:, 1])], axis=1)


def test_map_geometry_layers(tiny_world):
    geometry = map_geometry(tiny_world)
    assert len(geometry.road_segments) == len(tiny_world.patches)
    assert sum(s.is_intersection for s in geometry.road_segments) == sum(p.is_intersection for p in tiny_world.patches)
    union = geometry.drivable_union()
    assert abs(union.area - tiny_world.drivable_area.area) < 1.0
    lanes = {lane.id: i for i, lane in enumerate(tiny_world.lanes)}
    for lane, record in zip(tiny_world.lanes, geometry.lanes):
        assert record.outgoing == tuple(lanes[s] for s in lane.successors)
        assert Polygon(record.polygon.exterior_xy).buffer(0).difference(tiny_world.drivable_area).area < 0.05


def test_scene_longer_than_the_drive_is_an_error(tiny_world):
    drive = plan_drive(tiny_world, DriveConfig(duration_s=3.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match="need a"):
        scene_spec("scene-0061", drive, 1_533_150_000_000_000, n_keyframes=40)
