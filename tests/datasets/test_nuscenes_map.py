"""MapTracker's ped-crossing clean-up and the per-frame layer query, on hand-made shapes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from nuscenes.map_expansion.map_api import NuScenesMap
from shapely import affinity
from shapely.geometry import Polygon, box

from histrackmap.datasets.nuscenes_map import LocationLayers, extract_frame, merge_ped_crossings
from histrackmap.synthetic.nuscenes_straight_road import StraightRoad, straight_road_dataset
from histrackmap.synthetic.nuscenes_writer import MapPolygon, NuScenesMapGeometry, write_nuscenes_dataroot
from histrackmap.types import MapClass, Roi


def test_pieces_of_one_crossing_are_merged():
    # one 2 m x 20 m crossing drawn as two touching halves with parallel long axes
    merged = merge_ped_crossings([box(0, 0, 2, 10), box(0, 10, 2, 20)])
    assert len(merged) == 1
    assert merged[0].area == pytest.approx(40.0) and merged[0].bounds == pytest.approx((0, 0, 2, 20))


def test_crossings_at_right_angles_stay_apart():
    # an L of two crossings: long axes perpendicular (first pass), equal areas (second pass)
    merged = merge_ped_crossings([box(0, 0, 20, 4), box(0, 0, 4, 20)])
    assert len(merged) == 2
    assert [p.bounds for p in merged] == [pytest.approx((0, 0, 20, 4)), pytest.approx((0, 0, 4, 20))]


def test_parallel_crossings_side_by_side_stay_apart():
    # parallel and with overlapping envelopes (turned 45 deg) but filling only 160 / 280 of their hull
    a = affinity.rotate(box(0, 0, 20, 4), 45, origin=(0, 0))
    b = affinity.rotate(box(0, 10, 20, 14), 45, origin=(0, 0))
    assert a.envelope.intersects(b.envelope)
    assert len(merge_ped_crossings([a, b])) == 2


def test_small_pieces_dropped_and_order_is_largest_first():
    sliver = box(100, 0, 100.2, 3)  # 0.6 m^2: dropped
    small = box(50, 0, 50.5, 3)  # 1.5 m^2, covered by nothing: kept
    big = box(0, 0, 4, 14)
    merged = merge_ped_crossings([sliver, small, big])
    assert [p.area for p in merged] == pytest.approx([56.0, 1.5])


def test_split_crossing_in_a_map_comes_out_as_one_contour(tmp_path: Path):
    """The crossing of a straight road (heading 0) is stored as two halves across the road."""
    road = StraightRoad(origin_xy=(10.0, 50.0), heading_rad=0.0, length_m=100.0, crossing_s_m=())
    halves = (road.rectangle(50, 54, -7, 0), road.rectangle(50, 54, 0, 7))
    base = road.geometry()
    geometry = NuScenesMapGeometry(road_segments=base.road_segments, lanes=base.lanes, ped_crossings=halves,
                                   road_dividers=base.road_dividers, lane_dividers=base.lane_dividers)
    scene = road.scene("scene-0103", start_s_m=40, lane_t_m=1.75, speed_mps=10, n_keyframes=1,
                       start_timestamp_us=1_533_000_000_000_000)
    spec = straight_road_dataset(road, (scene,))
    spec = type(spec)(spec.location, geometry, spec.scenes, spec.rig, spec.version)
    root = write_nuscenes_dataroot(tmp_path / "root", spec)
    layers = LocationLayers.from_map(NuScenesMap(str(root), "singapore-onenorth"))
    # query straight at the LiDAR pose: x = 10 + 40 + 0.94, y = 50 + 1.75, LiDAR yaw (patch angle) = -90 deg
    instances = extract_frame(layers, (50.94, 51.75), -90.0, Roi(60, 30))
    crossings = [points for cls, points in instances if cls == MapClass.PED_CROSSING]
    assert len(crossings) == 1
    outline = Polygon(crossings[0])
    # s in [50, 54] -> x = s - 40.94; t in [-7, 7] -> y = t - 1.75
    assert outline.area == pytest.approx(56.0) and outline.exterior.is_ccw
    assert outline.bounds == pytest.approx((9.06, -8.75, 13.06, 5.25))
    np.testing.assert_allclose(crossings[0][0], crossings[0][-1])
    assert [cls for cls, _ in instances].count(MapClass.DIVIDER) == 3
    assert [cls for cls, _ in instances].count(MapClass.BOUNDARY) == 2


def test_invalid_polygons_are_skipped_like_the_devkit(tmp_path: Path):
    road = StraightRoad(origin_xy=(10.0, 50.0), heading_rad=0.0, length_m=100.0, crossing_s_m=())
    bowtie = MapPolygon([[60.0, 45.0], [64.0, 55.0], [64.0, 45.0], [60.0, 55.0]])  # self-intersecting
    base = road.geometry()
    geometry = NuScenesMapGeometry(road_segments=base.road_segments, lanes=base.lanes, ped_crossings=(bowtie,))
    scene = road.scene("scene-0103", start_s_m=40, lane_t_m=1.75, speed_mps=10, n_keyframes=1,
                       start_timestamp_us=1_533_000_000_000_000)
    spec = straight_road_dataset(road, (scene,))
    root = write_nuscenes_dataroot(tmp_path / "root", type(spec)(spec.location, geometry, spec.scenes, spec.rig))
    layers = LocationLayers.from_map(NuScenesMap(str(root), "singapore-onenorth"))
    instances = extract_frame(layers, (50.94, 51.75), -90.0, Roi(60, 30))
    assert [cls for cls, _ in instances] == [MapClass.BOUNDARY, MapClass.BOUNDARY]
