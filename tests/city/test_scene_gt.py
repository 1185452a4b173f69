"""The scene GT's GlobalMapNet half (histrackmap.city.scene_gt) and the driven area of ego poses."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from histrackmap.city.gmn_gt import GmnMap
from histrackmap.city.gmn_gt_av2 import Av2Sources
from histrackmap.city.region import driven_area, patch_boxes
from histrackmap.city.scene_gt import (city_gmn_map, fold_gmn, gmn_from_table, gmn_table, map_file, sources_from_table,
                                       sources_table)
from histrackmap.types import MapClass, Roi


def _map() -> GmnMap:
    lines = (np.array([[0.0, 0.0], [50.0, 0.0]]), np.array([[0.0, 5.0], [50.0, 5.0]]),
             np.array([[300.0, 0.0], [350.0, 0.0]]), np.array([[10.0, -2.0], [14.0, -2.0], [14.0, 2.0], [10.0, -2.0]]))
    return GmnMap(np.array([MapClass.BOUNDARY, MapClass.DIVIDER, MapClass.DIVIDER, MapClass.PED_CROSSING]), lines)


def test_patch_box_is_globalmapnets_rotated_by_the_yaw_only():
    # yaw 30 deg, pitch 10 deg: the box keeps its 60 x 30 m (the 2 x 2 block of R would shrink x by cos 10)
    yaw, pitch = np.radians(30.0), np.radians(10.0)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    pose = np.eye(4)
    pose[:3, :3] = rz @ ry
    pose[:3, 3] = [100.0, 50.0, 3.0]
    box = patch_boxes(pose[None], Roi())[0]
    assert box.area == pytest.approx(1800.0)
    corners = shapely.get_coordinates(box)[:4]
    # corner (+30, +15) of the ego frame, rotated by 30 deg about (100, 50)
    expected = np.array([100 + 30 * np.cos(yaw) - 15 * np.sin(yaw), 50 + 30 * np.sin(yaw) + 15 * np.cos(yaw)])
    assert np.min(np.linalg.norm(corners - expected, axis=1)) < 1e-9


def test_meeting_keeps_the_elements_the_area_touches_uncut():
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[:, 0, 3] = [10.0, 20.0]
    area = driven_area(poses, Roi())  # x in [-20, 50], y in [-15, 15]
    gmn = _map()
    np.testing.assert_array_equal(gmn.meeting(area), [0, 1, 3])
    indices, back = gmn_from_table(gmn_table(gmn, gmn.meeting(area)))
    np.testing.assert_array_equal(indices, [0, 1, 3])
    np.testing.assert_array_equal(back.lines[1], gmn.lines[1])  # uncut: the cut is the score's
    np.testing.assert_array_equal(back.class_ids, [MapClass.BOUNDARY, MapClass.DIVIDER, MapClass.PED_CROSSING])


def test_city_union_by_index_keeps_each_element_once_in_map_order():
    gmn = _map()
    empty = sources_table(Av2Sources((), (), ()))
    first = (gmn_table(gmn, np.array([1, 3])), empty)
    second = (gmn_table(gmn, np.array([0, 1, 2])), empty)
    city = fold_gmn(fold_gmn(None, first), second)
    union = city_gmn_map(*city)
    assert len(union) == 4
    np.testing.assert_array_equal(union.class_ids, gmn.class_ids)


def test_av2_city_gt_is_built_from_the_union_of_its_logs_records():
    square = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0], [0.0, 10.0, 0.0]])
    log_a = Av2Sources((), (), ((1, square),))
    log_b = Av2Sources((), (), ((1, square + [10.0, 0.0, 0.0]),))  # the same area id, cropped further east
    empty = gmn_table(GmnMap(np.zeros(0, dtype=np.int64), ()), np.zeros(0, dtype=np.int64))
    city = fold_gmn((empty, sources_table(log_a)), (empty, sources_table(log_b)))
    gmn = city_gmn_map(*city)
    assert len(gmn) == 1  # one boundary: the 20 x 10 ring of both crops
    assert shapely.Polygon(gmn.lines[0]).area == pytest.approx(200.0)
    round_trip = sources_from_table(sources_table(log_b))
    np.testing.assert_array_equal(round_trip.drivable[0][1], log_b.drivable[0][1])


def test_map_file_of_a_scene():
    assert map_file("nuscenes", "boston-seaport", ()) == "maps/expansion/boston-seaport.json"
    files = ("sensor/val/log1/city_SE3_egovehicle.feather", "sensor/val/log1/map",
             "sensor/val/log1/map/log_map_archive_log1____WDC_city_1.json")
    assert map_file("av2", "WDC", files) == files[2]
    with pytest.raises(ValueError, match="log_map_archive"):
        map_file("av2", "WDC", files[:2])


def test_scene_gap_cuts_globalmapnets_gt_by_the_ego_pose_not_the_local_frame():
    """A frame whose local frame (the LiDAR) sits 20 m ahead of the ego: the GT divider x 25 .. 40
    is cut at the ego box's edge (x 30); the map's element x 25 .. 30 is then a TP at every threshold."""
    import pyarrow as pa

    import data_specs.frames
    from data_specs.common import poses_to_arrow
    from histrackmap.merge.geoparquet import with_geo_metadata
    from pipelines.stages.gap import scene_gap
    from pipelines.stages.gmn_columns import gmn_columns

    ego = np.eye(4)
    lidar = np.eye(4)
    lidar[0, 3] = 20.0
    frames = data_specs.frames.validate(pa.table({
        "dataset": ["av2"], "scene_id": ["s"], "frame_index": pa.array([0], pa.int32()),
        "timestamp_ns": pa.array([0], pa.int64()), "sample_token": ["t"], "location": ["PIT"],
        "local2global": poses_to_arrow(lidar[None]), "ego2global": poses_to_arrow(ego[None]),
        "cameras": pa.array([[]], pa.list_(data_specs.frames.CAMERA_TYPE))}))
    gmn = GmnMap(np.array([MapClass.DIVIDER]), (np.array([[25.0, 0.0], [40.0, 0.0]]),))
    line = shapely.LineString([(25.0, 0.0), (30.0, 0.0)])
    table = pa.table({"dataset": ["av2"], "scene_id": ["s"], "instance_id": pa.array([0], pa.int64()),
                      "class_id": pa.array([1], pa.int8()), "score": pa.array([0.9], pa.float32()),
                      "n_frames": pa.array([1], pa.int32()), "first_frame": pa.array([0], pa.int32()),
                      "last_frame": pa.array([0], pa.int32()), "geometry": [shapely.to_wkb(line)]})
    columns = gmn_columns(scene_gap(frames, gmn, with_geo_metadata(table, "av2 city frame (PIT)"), Roi()))
    assert columns["GMN_GAP_div"] == pytest.approx(1.0)
    assert columns["GMN_GAP_ped"] is None and columns["GMN_GAP_bou"] is None
