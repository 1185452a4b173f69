"""The synthetic AV2 log: av2's own loaders read it, its files match the real log's formats, the
AV2 extractor's ground truth equals the world's geometry, and the images show the map."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.feather as feather
import pytest
import shapely
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
from av2.map.map_api import ArgoverseStaticMap
from av2.structures.sweep import Sweep
from shapely.geometry import Polygon

from histrackmap.datasets import api
from histrackmap.synthetic.av2_writer import Av2LogSpec, crop_world, write_av2_log
from histrackmap.synthetic.config import DriveConfig
from histrackmap.synthetic.rig import RING_CAMERAS, se3_from_quat
from histrackmap.synthetic.route import plan_drive

REAL_LOG = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def test_av2_loaders_read_the_log(av2_tiny):
    loader = AV2SensorDataLoader(av2_tiny.root / "sensor" / "val", av2_tiny.root / "sensor" / "val")
    log_id = av2_tiny.spec.log_id
    assert loader.get_log_ids() == [log_id]
    assert loader.get_city_name(log_id) == "PIT"
    sweeps = loader.get_ordered_log_lidar_timestamps(log_id)
    assert len(sweeps) == av2_tiny.spec.n_sweeps
    assert np.all(np.diff(sweeps) > 99_000_000) and np.all(np.diff(sweeps) < 101_000_000)  # 10 Hz
    assert all(t % 1000 == 0 for t in sweeps)  # sweeps on whole microseconds
    for camera in RING_CAMERAS:
        path = loader.get_closest_img_fpath(log_id, camera, sweeps[5])
        assert path is not None and path.exists()
        assert abs(int(path.stem) - sweeps[5]) <= 8_000_000  # within 8 ms (docs/data.md asks 25 ms)
        assert int(path.stem) % 1000 != 0  # cameras are not on the sweep's microsecond grid
        pinhole = loader.get_log_pinhole_camera(log_id, camera)
        image = cv2.imread(str(path))
        assert image.shape == (pinhole.height_px, pinhole.width_px, 3)
        loader.get_city_SE3_ego(log_id, int(path.stem))  # a pose at every image time
    sweep = Sweep.from_feather(loader.get_lidar_fpath(log_id, sweeps[0]))
    assert len(sweep) == 720 and np.allclose(sweep.xyz[:, 2], -0.33, atol=0.05)  # ground returns
    # the ego drives on the world's lanes: its pose is on a lane centre line, 0.33 m above the road
    pose = loader.get_city_SE3_ego(log_id, sweeps[0])
    assert pose.translation[2] == pytest.approx(0.33)
    start = av2_tiny.drive.route.points[0]
    assert np.linalg.norm(pose.translation[:2] - start) < 1e-6


def test_map_archive_loads_and_matches_the_world(av2_tiny):
    map_dir = av2_tiny.log_dir / "map"
    (path,) = map_dir.glob("log_map_archive_*.json")
    assert path.name == f"log_map_archive_{av2_tiny.spec.log_id}____PIT_city_70000.json"
    static_map = ArgoverseStaticMap.from_json(path)
    world = av2_tiny.world
    lanes = {lane.id: lane for lane in world.lanes}
    # the log map holds the roads and junctions within 120 m of the drive, whole
    poses = feather.read_table(av2_tiny.log_dir / "city_SE3_egovehicle.feather").to_pandas()
    drive = shapely.MultiPoint(poses[["tx_m", "ty_m"]].to_numpy())
    near = {p.block_id for p in world.patches if Polygon(p.polygon).distance(drive) <= 120.0}
    assert set(static_map.vector_lane_segments) == {lane.id for lane in world.lanes if lane.block_id in near}
    assert near
    # a tighter margin keeps fewer blocks, whole: every kept lane's neighbours are kept too
    lanes_near, crossings_near, patches_near = crop_world(world, poses[["tx_m", "ty_m"]].to_numpy(), 5.0)
    kept = {lane.id for lane in lanes_near}
    assert 0 < len({p.block_id for p in patches_near}) < len({p.block_id for p in world.patches})
    assert all(n in kept for lane in lanes_near for n in (lane.left_neighbor_id, lane.right_neighbor_id) if n is not None)
    for lane_id, segment in static_map.vector_lane_segments.items():
        ours = lanes[lane_id]
        assert np.allclose(segment.left_lane_boundary.xyz[:, :2], ours.left_boundary, atol=6e-4)
        assert segment.left_mark_type.value == ours.left_mark.value
        assert segment.is_intersection == ours.is_intersection
        assert segment.successors == [s for s in ours.successors if s in static_map.vector_lane_segments]
    assert {c.id for c in world.crosswalks if c.road_id in near} == set(static_map.vector_pedestrian_crossings)
    for crossing in (c for c in world.crosswalks if c.road_id in near):
        polygon = static_map.vector_pedestrian_crossings[crossing.id].polygon[:, :2]
        assert np.allclose(polygon[:4], crossing.polygon, atol=6e-4)
    with_raster = ArgoverseStaticMap.from_map_dir(map_dir, build_raster=True)
    x, y = poses[["tx_m", "ty_m"]].to_numpy()[0]
    assert with_raster.raster_ground_height_layer.get_ground_height_at_xy(np.array([[x, y, 0.0]]))[0] == 0.0


def test_files_have_the_real_logs_columns_and_types(av2_tiny, av2_dataroot):
    real = av2_dataroot / "sensor" / "val" / REAL_LOG
    for name in ("city_SE3_egovehicle.feather", "calibration/egovehicle_SE3_sensor.feather",
                 "calibration/intrinsics.feather"):
        ours = feather.read_table(av2_tiny.log_dir / name).schema.remove_metadata()
        theirs = feather.read_table(real / name).schema.remove_metadata()
        assert ours.equals(theirs), name
    sensors = feather.read_table(av2_tiny.log_dir / "calibration/egovehicle_SE3_sensor.feather")
    assert sensors.column("sensor_name").to_pylist() == feather.read_table(
        real / "calibration/egovehicle_SE3_sensor.feather").column("sensor_name").to_pylist()
    real_map = json.loads(next((real / "map").glob("log_map_archive_*.json")).read_text())
    our_map = json.loads(next((av2_tiny.log_dir / "map").glob("log_map_archive_*.json")).read_text())
    assert set(our_map) == set(real_map)
    for layer in real_map:
        assert set(next(iter(our_map[layer].values()))) == set(next(iter(real_map[layer].values()))), layer
    assert set(json.loads(next((av2_tiny.log_dir / "map").glob("*Sim2_city.json")).read_text())) == {"R", "t", "s"}


def test_extracted_ground_truth_is_the_worlds_geometry(av2_tiny, checks):
    (scene,) = api.list_scenes("av2", av2_tiny.root, "val")
    assert scene.n_frames == len(range(0, av2_tiny.spec.n_sweeps, 4))
    extracted = api.extract_scene("av2", av2_tiny.root, scene, "val")
    frames, gt = extracted.frames.to_pylist(), extracted.gt_instances.to_pylist()
    local2global = np.array([f["local2global"] for f in frames]).reshape(-1, 4, 4)
    errors = checks.gt_errors(av2_tiny.world, frames, gt, local2global)
    assert errors["frames_with_dividers"] == len(frames)
    assert errors["div_vertex"] < 0.05  # every divider vertex on a world divider
    assert errors["div_clip"] < 0.25  # ROI cut points lie on the 0.2 m simplification of the divider
    assert errors["div_cover"] < 0.25  # and every world divider in the ROI is covered
    assert errors["bnd_vertex"] < 0.05 and errors["bnd_cover"] < 0.05
    assert errors["crossings"] > 0 and errors["crossings_found"] == errors["crossings"]


def test_images_show_paint_on_the_extracted_dividers(av2_tiny, checks):
    (scene,) = api.list_scenes("av2", av2_tiny.root, "val")
    extracted = api.extract_scene("av2", av2_tiny.root, scene, "val")
    poses = feather.read_table(av2_tiny.log_dir / "city_SE3_egovehicle.feather").to_pandas().set_index("timestamp_ns")
    totals = dict(divider_points=0, divider_hits=0, centre_points=0, centre_asphalt=0, sky_pixels=0, sky_ok=0)
    shifted = dict(divider_points=0, divider_hits=0)
    gt = extracted.gt_instances.to_pylist()
    for frame in extracted.frames.to_pylist():
        local2global = np.array(frame["local2global"]).reshape(4, 4)
        dense = []
        for g in gt:
            if g["frame_index"] == frame["frame_index"] and g["class_id"] == 1:
                points = np.asarray(g["points"])
                steps = np.linspace(0.0, 1.0, max(2, int(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)) / 0.25)))
                dense.append(_along(points, steps))
        dense = checks.painted(av2_tiny.world, np.concatenate(dense) @ local2global[:2, :2].T + local2global[:2, 3])
        centres = checks.lane_centres(av2_tiny.world)
        for camera in frame["cameras"]:
            row = poses.loc[camera["timestamp_ns"]]  # the ego at the image's own time (motion compensated)
            city_SE3_ego = se3_from_quat(row[["qw", "qx", "qy", "qz"]].to_numpy(), row[["tx_m", "ty_m", "tz_m"]].to_numpy())
            global_SE3_cam = city_SE3_ego @ np.array(camera["cam2ego"]).reshape(4, 4)
            image = cv2.imread(str(av2_tiny.root / camera["image_path"]))[:, :, ::-1]
            K = np.array(camera["intrinsics"]).reshape(3, 3)
            result = checks.projection(image, K, global_SE3_cam, dense, centres)
            for key in totals:
                totals[key] += result[key]
            # control: the same check with the camera panned by 2 degrees must fail
            pan = np.eye(4)
            pan[[0, 0, 2, 2], [0, 2, 0, 2]] = [np.cos(0.035), np.sin(0.035), -np.sin(0.035), np.cos(0.035)]
            wrong = checks.projection(image, K, global_SE3_cam @ pan, dense, centres)
            for key in shifted:
                shifted[key] += wrong[key]
    assert totals["divider_points"] > 500
    assert totals["divider_hits"] >= 0.95 * totals["divider_points"]
    assert totals["centre_asphalt"] >= 0.95 * totals["centre_points"] > 500
    assert totals["sky_ok"] >= 0.99 * totals["sky_pixels"] > 0
    assert shifted["divider_hits"] < 0.8 * shifted["divider_points"]


def _along(points: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    u = fractions * arc[-1]
    return np.stack([np.interp(u, arc, points[:, 0]), np.interp(u, arc, points[:, 1])], axis=1)


def test_bad_input(tmp_path, tiny_world):
    with pytest.raises(ValueError, match="split"):
        Av2LogSpec(log_id="abc", split="training")
    with pytest.raises(ValueError, match="log id"):
        Av2LogSpec(log_id="a_b")
    with pytest.raises(ValueError, match="whole microsecond"):
        Av2LogSpec(log_id="abc", start_timestamp_ns=1_000_000_000_000_001)
    spec = Av2LogSpec(log_id="abc", n_sweeps=50)
    short = plan_drive(tiny_world, DriveConfig(duration_s=2.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match="50 sweeps need"):
        write_av2_log(tmp_path, tiny_world, short, spec)
    assert not (tmp_path / "sensor" / "val" / "abc").exists()


def test_existing_log_is_not_overwritten_by_default(av2_tiny):
    with pytest.raises(FileExistsError):
        write_av2_log(av2_tiny.root, av2_tiny.world, av2_tiny.drive, av2_tiny.spec)
    assert Path(av2_tiny.log_dir / "map").is_dir()
