"""Divider / boundary stitching on hand-made observations (numbers worked out by hand)."""

from __future__ import annotations

import numpy as np
import shapely

from histrackmap.merge.config import MergeConfig
from histrackmap.merge.lines import close_if_ring, merge_line_track, project, stitch, with_weight

CONFIG = MergeConfig()


def _line(*points: tuple[float, float]) -> np.ndarray:
    return np.asarray(points, dtype=np.float64)


def _merge(observations: list[np.ndarray], *, boundary: bool, config: MergeConfig = CONFIG):
    buffers = shapely.buffer(np.array([shapely.linestrings(o) for o in observations], dtype=object),
                             config.buffer_m, quad_segs=4)
    return merge_line_track(observations, list(range(len(observations))), buffers, boundary=boundary, config=config)


def test_project_gives_arc_length_distance_and_foot():
    line = _line((0, 0), (10, 0), (10, 10))
    cum = np.array([0.0, 10.0, 20.0])
    s, d, foot = project(_line((4, 2), (12, 6), (-3, -4)), line, cum)
    np.testing.assert_allclose(s, [4.0, 16.0, 0.0])
    np.testing.assert_allclose(d, [2.0, 2.0, 5.0])
    np.testing.assert_allclose(foot, [[4, 0], [10, 6], [0, 0]])


def test_running_mean_of_three_parallel_observations():
    # Same span at y = 0, 0.3, 0.6: P's vertices end at the mean, (0 + 0.3 + 0.6) / 3 = 0.3,
    # with weight 3; a 50/50 blend (MapTracker) would give 0.375.
    xs = np.linspace(0.0, 20.0, 11)
    pieces = _merge([np.c_[xs, np.full(11, y)] for y in (0.0, 0.3, 0.6)], boundary=False,
                    config=MergeConfig(working_tolerance_m=0.0))
    assert len(pieces) == 1
    coords = pieces[0].coords
    np.testing.assert_allclose(coords[:, 1], 0.3, atol=1e-12)
    np.testing.assert_allclose(coords[1:-1, 2], 3.0)  # interior vertices hold three observations
    assert pieces[0].frames == {0, 1, 2}


def test_reversed_observation_is_aligned_first():
    p = with_weight(_line((0, 0), (10, 0), (20, 0)))
    forward = stitch(p, with_weight(_line((10, 0.2), (20, 0.2), (30, 0.2))), CONFIG)
    backward = stitch(p, with_weight(_line((30, 0.2), (20, 0.2), (10, 0.2))), CONFIG)
    np.testing.assert_allclose(forward, backward)
    # head from P (0..10), the shared vertices averaged (y 0.1), tail from Q (20..30)
    np.testing.assert_allclose(forward[:, :2], [[0, 0], [10, 0.1], [20, 0.1], [30, 0.2]], atol=1e-12)


def test_longer_head_and_tail_win():
    # P covers 0..30, Q covers -10..20: Q's head (-10..0, 10 m) is longer than P's (none);
    # P's tail (20..30) is longer than Q's (none).
    p = with_weight(_line((0, 0), (10, 0), (20, 0), (30, 0)))
    q = with_weight(_line((-10, 0), (0, 0), (10, 0), (20, 0)))
    merged = stitch(p, q, MergeConfig(working_tolerance_m=0.0))
    np.testing.assert_allclose(merged[:, :2], [[-10, 0], [0, 0], [10, 0], [20, 0], [30, 0]])


def test_disjoint_observations_make_two_pieces_and_near_ends_join():
    far = _merge([_line((0, 0), (10, 0)), _line((12.5, 0), (22.5, 0))], boundary=False)  # 2.5 m apart
    assert len(far) == 2
    near = _merge([_line((0, 0), (10, 0)), _line((11.5, 0), (21.5, 0))], boundary=False)  # 1.5 m: buffers meet
    assert len(near) == 1
    np.testing.assert_allclose(near[0].coords[[0, -1], :2], [[0, 0], [21.5, 0]])


def test_observation_bridging_two_pieces_joins_them():
    pieces = _merge([_line((0, 0), (10, 0)), _line((30, 0), (40, 0)), _line((5, 0), (20, 0), (35, 0))],
                    boundary=False)
    assert len(pieces) == 1
    np.testing.assert_allclose(pieces[0].coords[[0, -1], :2], [[0, 0], [40, 0]])
    assert pieces[0].frames == {0, 1, 2}


def test_boundary_skips_observation_more_than_95_percent_covered():
    # Q lies 0.02 m off P, inside its span: its 1 m buffer is ~99 % inside P's. A boundary
    # keeps P exactly; a divider averages Q in (y 0.01 where they overlap).
    p = _line((0, 0), (10, 0), (20, 0), (30, 0), (40, 0))
    q = _line((5, 0.02), (15, 0.02), (25, 0.02), (35, 0.02))
    boundary = _merge([p, q], boundary=True)
    assert len(boundary) == 1
    np.testing.assert_array_equal(boundary[0].coords[:, 1], 0.0)  # not averaged
    np.testing.assert_array_equal(boundary[0].coords[[0, -1], :2], [[0, 0], [40, 0]])
    assert boundary[0].frames == {0, 1}
    # ... but where it runs past the piece's end it still lengthens it (not with the option off)
    longer = _line((5, 0.02), (15, 0.02), (25, 0.02), (35, 0.02), (41, 0.02))
    extended = _merge([p, longer], boundary=True)
    np.testing.assert_array_equal(extended[0].coords[-1, :2], [41, 0.02])
    np.testing.assert_array_equal(extended[0].coords[:-1, 1], 0.0)
    kept = _merge([p, longer], boundary=True, config=MergeConfig(extend_covered_boundaries=False))
    np.testing.assert_array_equal(kept[0].coords[:, :2], p)
    divider = _merge([p, q], boundary=False, config=MergeConfig(working_tolerance_m=0.0))
    middle = (divider[0].coords[:, 0] > 5) & (divider[0].coords[:, 0] < 35)
    np.testing.assert_allclose(divider[0].coords[middle, 1], 0.01, atol=1e-12)


def test_boundary_ring_stays_closed():
    ring = _line((0, 0), (20, 0), (20, 20), (0, 20), (0, 0))
    partial = _line((5, 0.3), (20.3, 0.3), (20.3, 15))  # an open piece of the same ring, shifted
    pieces = _merge([ring, partial], boundary=True)
    assert len(pieces) == 1
    np.testing.assert_array_equal(pieces[0].coords[:, :2], ring)
    assert pieces[0].closed and pieces[0].frames == {0, 1}


def test_boundary_arcs_around_an_island_close_into_a_ring():
    # Three overlapping 150-degree arcs of a 10 m circle: 0-150, 120-270, 240-390 degrees.
    def arc(start_deg: float, end_deg: float) -> np.ndarray:
        angles = np.radians(np.arange(start_deg, end_deg + 1e-9, 10.0))
        return np.c_[10 * np.cos(angles), 10 * np.sin(angles)]

    pieces = _merge([arc(0, 150), arc(120, 270), arc(240, 390)], boundary=True)
    assert len(pieces) == 1 and pieces[0].closed
    xy = pieces[0].coords[:, :2]
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1]), 10.0, atol=1e-9)  # every vertex on the circle
    ring = shapely.Polygon(xy)
    # the inscribed 36-gon: area 0.5 * 36 * 100 * sin(10 deg)
    np.testing.assert_allclose(ring.area, 0.5 * 36 * 100 * np.sin(np.radians(10)), rtol=1e-9)


def test_close_if_ring_cuts_an_overrunning_tail():
    # Square walked from (0, 0) round to (0, 0) and 5 m beyond: cut where the start is passed.
    walked = with_weight(_line((0, 0), (20, 0), (20, 20), (0, 20), (0, 0.5), (0.5, -0.2), (5, -0.2)))
    closed = close_if_ring(walked, CONFIG)
    assert np.array_equal(closed[0, :2], closed[-1, :2])
    assert shapely.Polygon(closed[:, :2]).area > 390  # ~ the 20 x 20 square
    short = with_weight(_line((0, 0), (3, 0), (3, 3), (0, 0.5)))  # under min_ring_length_m
    assert np.array_equal(close_if_ring(short, CONFIG), short)
