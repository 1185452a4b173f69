"""Ped-crossing merge: convex hull of the track's points, area floor, canonical ring."""

from __future__ import annotations

import numpy as np
import shapely

from histrackmap.merge.config import MergeConfig
from histrackmap.merge.crossings import canonical_ring, merge_crossing_track


def test_hull_of_two_partial_observations_is_the_whole_crossing():
    # Seen as x in [0, 2.5] then x in [1.5, 4] of the 4 x 3 m crossing: hull area 12 m^2.
    first = np.array([[0, 0], [2.5, 0], [2.5, 3], [0, 3], [0, 0]], dtype=float)
    second = np.array([[1.5, 0], [4, 0], [4, 3], [1.5, 3], [1.5, 0]], dtype=float)
    polygon = merge_crossing_track([first, second], MergeConfig())
    assert polygon is not None
    np.testing.assert_allclose(polygon.area, 12.0)
    assert polygon.exterior.is_ccw
    assert set(map(tuple, shapely.get_coordinates(polygon.exterior))) == {(0, 0), (4, 0), (4, 3), (0, 3)}


def test_hull_under_two_square_metres_is_dropped():
    small = np.array([[0, 0], [1.2, 0], [1.2, 1.5], [0, 1.5], [0, 0]])  # 1.8 m^2
    large = np.array([[0, 0], [1.4, 0], [1.4, 1.5], [0, 1.5], [0, 0]])  # 2.1 m^2
    assert merge_crossing_track([small], MergeConfig()) is None
    np.testing.assert_allclose(merge_crossing_track([large], MergeConfig()).area, 2.1)
    assert merge_crossing_track([small], MergeConfig(min_crossing_area_m2=1.0)) is not None


def test_canonical_ring_starts_at_the_vertex_farthest_from_the_centroid():
    # Kite: centroid of the area is near (1.33, 0); (4, 0) is farthest. Given clockwise.
    kite = shapely.Polygon([(0, 1), (4, 0), (0, -1), (-1, 0)][::-1])
    ring = canonical_ring(kite)
    np.testing.assert_array_equal(ring[0], [4, 0])
    np.testing.assert_array_equal(ring[0], ring[-1])
    assert shapely.LinearRing(ring).is_ccw


def test_simplification_removes_a_vertex_within_half_a_metre():
    # A 10 x 4 crossing with one point 0.3 m outside the long edge: the hull's extra vertex goes.
    points = np.array([[0, 0], [10, 0], [10, 4], [5, 4.3], [0, 4], [0, 0]], dtype=float)
    polygon = merge_crossing_track([points], MergeConfig())
    assert len(shapely.get_coordinates(polygon.exterior)) == 5
    kept = merge_crossing_track([points], MergeConfig(simplify_m=0.0))
    assert len(shapely.get_coordinates(kept.exterior)) == 6


def test_union_keeps_a_crossing_that_is_not_convex():
    # An L of two 4 x 1 m arms seen in two frames (one arm each, overlapping at the corner): the
    # union is the L (7 m^2), the hull fills in its corner triangle (11.5 m^2).
    arm_x = np.array([[0, 0], [4, 0], [4, 1], [0, 1], [0, 0]], dtype=float)
    arm_y = np.array([[0, 0], [1, 0], [1, 4], [0, 4], [0, 0]], dtype=float)
    union = merge_crossing_track([arm_x, arm_y], MergeConfig(crossing="union", simplify_m=0.0))
    np.testing.assert_allclose(union.area, 7.0)
    assert union.exterior.is_ccw
    hull = merge_crossing_track([arm_x, arm_y], MergeConfig(simplify_m=0.0))
    np.testing.assert_allclose(hull.area, 11.5)


def test_union_of_two_partial_observations_is_the_whole_crossing_and_keeps_the_largest_part():
    first = np.array([[0, 0], [2.5, 0], [2.5, 3], [0, 3], [0, 0]], dtype=float)
    second = np.array([[1.5, 0], [4, 0], [4, 3], [1.5, 3], [1.5, 0]], dtype=float)
    stray = np.array([[10, 0], [11, 0], [11, 2.5], [10, 2.5], [10, 0]], dtype=float)  # 2.5 m^2, apart
    polygon = merge_crossing_track([first, second, stray], MergeConfig(crossing="union"))
    np.testing.assert_allclose(polygon.area, 12.0)
    assert set(map(tuple, shapely.get_coordinates(polygon.exterior))) == {(0, 0), (4, 0), (4, 3), (0, 3)}


def test_union_of_a_self_crossing_observation_keeps_its_area_and_applies_the_floor():
    bow = np.array([[0, 0], [2, 2], [2, 0], [0, 2], [0, 0]], dtype=float)  # two 1 m^2 triangles
    assert merge_crossing_track([bow], MergeConfig(crossing="union")) is None  # 1 m^2 < 2 m^2
    kept = merge_crossing_track([bow], MergeConfig(crossing="union", min_crossing_area_m2=0.5))
    np.testing.assert_allclose(kept.area, 1.0)


def test_resolution_preserving_config_and_bad_mode():
    config = MergeConfig.resolution_preserving()
    assert (config.crossing, config.simplify_m) == ("union", 0.05)
    assert MergeConfig().crossing == "hull" and MergeConfig().simplify_m == 0.5  # MapTracker's
    import pytest

    with pytest.raises(ValueError, match="crossing"):
        MergeConfig(crossing="convex")
