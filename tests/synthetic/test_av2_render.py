"""Rendering a real AV2 log from its vector map (the shared log ships without sensor files)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import shapely
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
from av2.map.map_api import ArgoverseStaticMap
from shapely.geometry import LineString

from histrackmap.datasets import api
from histrackmap.synthetic.av2_render import render_av2_log
from histrackmap.synthetic.rig import RING_CAMERAS

LOG = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SOLID = ("SOLID_WHITE", "SOLID_YELLOW", "DOUBLE_SOLID_YELLOW", "DOUBLE_SOLID_WHITE")


@pytest.fixture(scope="module")
def rendered(av2_dataroot, tmp_path_factory):
    out = tmp_path_factory.mktemp("real_av2")
    return render_av2_log(av2_dataroot / "sensor" / "val" / LOG, out, every=10)


def test_rendered_log_loads_and_extracts(rendered):
    loader = AV2SensorDataLoader(rendered.parent, rendered.parent)
    sweeps = loader.get_ordered_log_lidar_timestamps(LOG)
    assert len(sweeps) == 16  # 157 sweeps, every 10th
    for camera in RING_CAMERAS:
        pinhole = loader.get_log_pinhole_camera(LOG, camera)
        path = loader.get_closest_img_fpath(LOG, camera, sweeps[0])
        assert cv2.imread(str(path)).shape == (pinhole.height_px, pinhole.width_px, 3)
        assert {pinhole.width_px, pinhole.height_px} == {410, 310}  # 0.2 of 2048 x 1550
    (scene,) = api.list_scenes("av2", rendered.parents[2], "val")
    extracted = api.extract_scene("av2", rendered.parents[2], scene, "val")
    assert extracted.frames.num_rows == 4 and extracted.gt_instances.num_rows > 0


def test_solid_lane_marks_of_the_real_map_land_on_paint(rendered, checks):
    loader = AV2SensorDataLoader(rendered.parent, rendered.parent)
    static_map = ArgoverseStaticMap.from_map_dir(rendered / "map", build_raster=True)
    marks = [seg.left_lane_boundary.xyz[:, :2] for seg in static_map.vector_lane_segments.values() if seg.left_mark_type.value in SOLID]
    marks += [seg.right_lane_boundary.xyz[:, :2] for seg in static_map.vector_lane_segments.values() if seg.right_mark_type.value in SOLID]
    dense = np.concatenate([_dense(m) for m in marks])
    # keep mark points clear of crossings and of intersection lanes (where other paint is near)
    crossings = shapely.union_all([shapely.Polygon(c.polygon[:, :2]).buffer(1.0) for c in static_map.vector_pedestrian_crossings.values()])
    dense = dense[~shapely.contains_xy(crossings, dense[:, 0], dense[:, 1])]
    totals = dict(divider_points=0, divider_hits=0, sky_pixels=0, sky_ok=0)
    for ns in loader.get_ordered_log_lidar_timestamps(LOG)[::3]:
        city_SE3_ego = loader.get_city_SE3_ego(LOG, ns).transform_matrix
        ground = static_map.raster_ground_height_layer.get_ground_height_at_xy(city_SE3_ego[None, :3, 3])[0]
        ground_z = ground - city_SE3_ego[2, 3]  # the renderer's flat ground, in the ego frame (about -0.33 m)
        ego_xy = (dense - city_SE3_ego[:2, 3]) @ city_SE3_ego[:2, :2]  # map points on the ego's ground plane
        for camera in RING_CAMERAS:
            pinhole = loader.get_log_pinhole_camera(LOG, camera)
            ground_SE3_cam = pinhole.ego_SE3_cam.transform_matrix.copy()
            ground_SE3_cam[2, 3] -= ground_z
            image = cv2.imread(str(loader.get_closest_img_fpath(LOG, camera, ns)))[:, :, ::-1]
            result = checks.projection(image, pinhole.intrinsics.K, ground_SE3_cam, ego_xy, np.zeros((0, 2)), 20.0)
            for key in totals:
                totals[key] += result[key]
    assert totals["divider_points"] > 200
    assert totals["divider_hits"] >= 0.95 * totals["divider_points"]
    assert totals["sky_ok"] >= 0.99 * totals["sky_pixels"] > 0


def _dense(points: np.ndarray, step: float = 0.25) -> np.ndarray:
    line = LineString(points)
    return np.array([line.interpolate(t).coords[0] for t in np.arange(0.0, line.length, step)]).reshape(-1, 2)


def test_bad_input(tmp_path, av2_dataroot, rendered):
    with pytest.raises(ValueError, match="log_map_archive"):
        render_av2_log(tmp_path, tmp_path / "out")
    with pytest.raises(ValueError, match="every"):
        render_av2_log(av2_dataroot / "sensor" / "val" / LOG, tmp_path / "out", every=0)
    with pytest.raises(FileExistsError):
        render_av2_log(av2_dataroot / "sensor" / "val" / LOG, rendered.parents[2], every=10)
