"""GlobalMapNet's GT builders (histrackmap.city.gmn_gt, gmn_gt_av2) on maps small enough to work by hand."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from histrackmap.city.gmn_gt import GmnMap, nuscenes_gmn_map, union_crossings
from histrackmap.city.gmn_gt_av2 import Av2Sources, av2_gmn_map, join_dividers
from histrackmap.city.region import driven_area
from histrackmap.metrics.gap import clip_gt
from histrackmap.synthetic.nuscenes_map_writer import (Lane, MapLine, MapPolygon, NuScenesMapGeometry, RoadSegment,
                                                       write_map_files)
from histrackmap.types import MapClass, Roi

LOCATION = "boston-seaport"


def box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


@pytest.fixture
def small_map(tmp_path) -> GmnMap:
    """An L of two road segments (100 x 10 along x, then 10 x 60 up at the right end), a lane that
    sticks 2 m out of the road's left end, a street 200 m away with a 10 x 10 hole (a square
    island), one road and two lane dividers, and crossings: two 4 x 8 ones 3 m apart side by side
    (parallel, boxes apart), two overlapping ones at right angles, and two parallel ones whose
    boxes touch."""
    geometry = NuScenesMapGeometry(
        road_segments=(RoadSegment(MapPolygon(box(10, 10, 110, 20))), RoadSegment(MapPolygon(box(100, 20, 110, 80))),
                       RoadSegment(MapPolygon(box(300, 10, 340, 40), (box(315, 20, 325, 30),)))),
        lanes=(Lane(MapPolygon(box(8, 12, 30, 18))),),
        road_dividers=(MapLine(np.array([[10.0, 15.0], [100.0, 15.0]])),),
        lane_dividers=(MapLine(np.array([[300.0, 12.0], [340.0, 12.0]])), MapLine(np.array([[105.0, 20.0], [105.0, 80.0]]))),
        ped_crossings=(MapPolygon(box(40, 10, 44, 18)), MapPolygon(box(47, 10, 51, 18)),
                       MapPolygon(box(60, 10, 64, 18)), MapPolygon(box(58, 12, 66, 16)),
                       MapPolygon(box(80, 10, 84, 18)), MapPolygon(box(84, 11, 88, 19))),
    )
    write_map_files(tmp_path, geometry, LOCATION, "maps/prior.png")
    return nuscenes_gmn_map(tmp_path, LOCATION)


def test_nuscenes_boundaries_are_whole_rings_of_the_drivable_union(small_map):
    rings = small_map.of_class(MapClass.BOUNDARY)
    # the L with the lane's 2 m stub, then the far street's exterior, then its hole (centroid x + y order)
    assert len(rings) == 3
    areas = [shapely.Polygon(r) for r in rings]
    np.testing.assert_allclose(sorted(a.area for a in areas), [100.0, 1200.0, 100 * 10 + 10 * 60 + 2 * 6])
    for ring in rings:
        np.testing.assert_array_equal(ring[0], ring[-1])
    exterior = [r for r in rings if shapely.Polygon(r).area > 150]
    hole = [r for r in rings if shapely.Polygon(r).area == 100.0][0]
    assert all(not shapely.LinearRing(r).is_ccw for r in exterior)  # drivable area on the right
    assert shapely.LinearRing(hole).is_ccw


def test_nuscenes_dividers_as_they_are_sorted_by_centroid(small_map):
    dividers = small_map.of_class(MapClass.DIVIDER)
    # centroid x + y: road divider 55 + 15 = 70, lane divider 105 + 50 = 155, far one 320 + 12 = 332
    # (the map lists the far one before the other lane divider)
    np.testing.assert_array_equal(dividers[0], [[10, 15], [100, 15]])
    np.testing.assert_array_equal(dividers[1], [[105, 20], [105, 80]])
    np.testing.assert_array_equal(dividers[2], [[300, 12], [340, 12]])


def test_nuscenes_crossings_union_only_parallel_ones_whose_boxes_meet(small_map):
    crossings = small_map.of_class(MapClass.PED_CROSSING)
    areas = sorted(shapely.Polygon(c).area for c in crossings)
    # 40-44 and 47-51 stay apart (boxes 3 m apart); the cross at 60 stays two (at right angles);
    # 80-84 and 84-88 touch along x = 84 and are parallel: one of 64 m^2
    np.testing.assert_allclose(areas, [32.0, 32.0, 32.0, 32.0, 64.0])
    for c in crossings:
        assert shapely.LinearRing(c).is_ccw
        np.testing.assert_array_equal(c[0], c[-1])


def test_union_crossings_takes_parallel_later_ones_whose_boxes_meet_in_record_order():
    a = shapely.Polygon(box(0, 0, 4, 8))
    b = shapely.Polygon(box(4, 1, 8, 9))  # parallel, touching a
    c = shapely.Polygon(box(0, 7, 4, 15))  # parallel, overlapping a's box: joins a's union too
    d = shapely.Polygon(box(-2, 2, 10, 5))  # across a: its box meets a's but it is not parallel
    merged = union_crossings([a, b, c, d])
    assert len(merged) == 2
    np.testing.assert_allclose(sorted(p.area for p in merged), [36.0, 32.0 + 32.0 + 32.0 - 4.0])


def test_cut_of_a_ring_by_a_driven_area_follows_globalmapnets_intersection(small_map):
    # frames at x = 30 .. 60 along y = 15 heading +x: box x in [0, 90], y in [0, 30]
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [30.0, 40.0, 50.0, 60.0]
    poses[:, 1, 3] = 15.0
    area = driven_area(poses, Roi())
    pieces = clip_gt(small_map.of_class(MapClass.BOUNDARY), area)
    expected = shapely.intersection(shapely.LineString(small_map.of_class(MapClass.BOUNDARY)[0]), area)
    assert sum(shapely.LineString(p).length for p in pieces) == pytest.approx(expected.length)
    # the L's ring inside x <= 90: its bottom and top edges (x 10 .. 90) and, round the lane's stub at
    # x 8 .. 10, up 2, left 2, up 6, right 2, up 2
    assert expected.length == pytest.approx(2 * (90 - 10) + 2 + 2 + 6 + 2 + 2)


def test_av2_dividers_repeated_or_on_a_boundary_are_dropped_and_pieces_joined():
    z = 0.0
    lane = np.array([[0.0, 5.0, z], [10.0, 5.0, z]])
    same_lane_other_side = lane[::-1] + [0.0, 0.05, 0.0]  # the neighbour lane lists it again
    continues = np.array([[10.05, 5.0, z], [20.0, 5.0, z]])  # starts 5 cm from its end
    on_boundary = np.array([[0.0, 0.1, z], [20.0, 0.1, z]])
    drivable = np.array([[0.0, 0.0, z], [20.0, 0.0, z], [20.0, 10.0, z], [0.0, 10.0, z]])
    crossing = np.array([[2.0, 0.0, z], [2.0, 10.0, z], [5.0, 10.0, z], [5.0, 0.0, z]])  # edge1 then edge2 reversed
    sources = Av2Sources(dividers=((2, lane), (3, same_lane_other_side), (4, continues), (6, on_boundary)),
                         crossings=((7, crossing),), drivable=((9, drivable),))
    gmn = av2_gmn_map(sources)
    np.testing.assert_array_equal(gmn.class_ids, [MapClass.BOUNDARY, MapClass.DIVIDER, MapClass.PED_CROSSING])
    np.testing.assert_allclose(gmn.lines[1], [[0, 5], [10, 5], [10.05, 5], [20, 5]])
    assert not shapely.LinearRing(gmn.lines[0]).is_ccw
    assert shapely.LinearRing(gmn.lines[2]).is_ccw


def test_join_dividers_pairs_ends_in_its_order():
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[5.0, 0, 0], [0.05, 0, 0]])  # b's end meets a's start: b then a
    joined = join_dividers([a, b])
    assert len(joined) == 1
    np.testing.assert_allclose(joined[0][:, 0], [5.0, 0.05, 0.0, 1.0])
    far = np.array([[9.0, 9, 0], [10, 9, 0]])
    assert len(join_dividers([a, far])) == 2
