"""The world generator: deterministic, varied, topologically consistent, and strict about input."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, MultiLineString, Point, Polygon

from histrackmap.synthetic.config import WorldConfig
from histrackmap.synthetic.elements import DividerKind, MarkType
from histrackmap.synthetic.world import generate_world


def digest(world) -> str:  # noqa: ANN001
    h = hashlib.sha256()
    for lane in world.lanes:
        h.update(np.ascontiguousarray(lane.left_boundary).tobytes() + np.ascontiguousarray(lane.right_boundary).tobytes())
        h.update(repr((lane.id, lane.successors, lane.predecessors, lane.left_neighbor_id, lane.right_neighbor_id,
                       lane.left_mark, lane.is_intersection)).encode())
    for divider in world.dividers:
        h.update(np.ascontiguousarray(divider.points).tobytes() + np.ascontiguousarray(divider.paint_intervals_s).tobytes())
    for item in (*world.crosswalks, *world.patches):
        h.update(np.ascontiguousarray(item.polygon).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def world():
    return generate_world(WorldConfig(seed=0))


def test_same_seed_same_world_other_seed_other_world(world):
    assert digest(generate_world(WorldConfig(seed=0))) == digest(world)
    other = generate_world(WorldConfig(seed=1))
    assert digest(other) != digest(world)
    assert not np.allclose(other.junction_centers[:3], world.junction_centers[:3])


def test_the_default_world_has_the_variety_asked_for(world):
    # junctions: T and 4-way intersections and one roundabout
    arms = {}
    for lane in world.lanes:
        if not lane.is_intersection:
            for other in lane.successors:
                if world.lane_by_id[other].is_intersection:
                    arms.setdefault(world.lane_by_id[other].block_id, set()).add(lane.block_id)
    assert {3, 4} <= {len(roads) for roads in arms.values()}
    assert len(world.roundabout_centers) == 1
    ring = [lane for lane in world.lanes if lane.is_intersection
            and np.allclose(np.linalg.norm(lane.centerline - world.roundabout_centers[0], axis=1),
                            np.linalg.norm(lane.centerline[0] - world.roundabout_centers[0]), atol=1e-6)]
    assert len(ring) >= 6  # split at every entry and exit
    # 1-3 lanes per direction: count parallel neighbours of each road lane
    widths = set()
    for lane in world.lanes:
        if not lane.is_intersection and lane.right_neighbor_id is None:
            count, cursor = 1, lane
            while cursor.left_neighbor_id is not None and world.lane_by_id[cursor.left_neighbor_id].right_neighbor_id == cursor.id:
                cursor, count = world.lane_by_id[cursor.left_neighbor_id], count + 1
            widths.add(count)
    assert widths == {1, 2, 3}
    # paint: dashed white between same-direction lanes, yellow between directions
    marks = {d.mark for d in world.dividers}
    assert MarkType.DASHED_WHITE in marks and marks & {MarkType.DOUBLE_SOLID_YELLOW, MarkType.SOLID_YELLOW, MarkType.DASHED_YELLOW}
    assert all(d.mark == MarkType.DASHED_WHITE for d in world.dividers if d.kind == DividerKind.LANE)
    assert all("YELLOW" in d.mark.value for d in world.dividers if d.kind == DividerKind.ROAD)
    # lane drops: road lanes that narrow to nothing and end
    drops = [lane for lane in world.lanes if not lane.successors]
    assert drops and all(np.linalg.norm(lane.left_boundary[-1] - lane.right_boundary[-1]) < 1e-6 for lane in drops)
    # median islands: holes of the drivable area that lie inside one road
    holes = [Polygon(ring) for ring in world.drivable_area.interiors]
    assert any(h.area < 3000 and h.minimum_rotated_rectangle.length > 100 for h in holes)
    # curves: some road boundaries have a radius under 200 m
    assert any(_max_curvature(lane.left_boundary) > 1 / 200 for lane in world.lanes if not lane.is_intersection)
    # crosswalks at junction arms and a sidewalk around the drivable area
    assert len(world.crosswalks) >= 10
    assert world.sidewalk_area.area > 0.2 * world.drivable_area.area
    x0, y0, x1, y1 = world.bounds
    assert (x1 - x0) * (y1 - y0) < 4e6  # a few square kilometres at most


def _max_curvature(points: np.ndarray) -> float:
    if len(points) < 3:
        return 0.0
    a, b, c = points[:-2], points[1:-1], points[2:]
    cross = np.abs((b - a)[:, 0] * (c - b)[:, 1] - (b - a)[:, 1] * (c - b)[:, 0])
    lengths = np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1)
    return float(np.max(2 * cross / np.maximum(lengths, 1e-12)))


@pytest.mark.parametrize("seed", [0, 3])
def test_lane_graph_is_consistent(seed):
    world = generate_world(WorldConfig(seed=seed))
    by_id = world.lane_by_id
    for lane in world.lanes:
        for nxt in lane.successors:
            other = by_id[nxt]
            assert lane.id in other.predecessors
            # a successor starts where this lane ends, boundaries included
            assert np.allclose(lane.centerline[-1], other.centerline[0], atol=1e-6)
            assert np.allclose(lane.left_boundary[-1], other.left_boundary[0], atol=1e-6)
            assert np.allclose(lane.right_boundary[-1], other.right_boundary[0], atol=1e-6)
        for side, neighbour_id in (("left", lane.left_neighbor_id), ("right", lane.right_neighbor_id)):
            if neighbour_id is None:
                continue
            neighbour = by_id[neighbour_id]
            mine = lane.left_boundary if side == "left" else lane.right_boundary
            if side == "left" and neighbour.left_neighbor_id == lane.id:  # opposite direction
                assert np.allclose(mine, neighbour.left_boundary[::-1], atol=1e-9)
            else:  # same direction
                assert (neighbour.right_neighbor_id if side == "left" else neighbour.left_neighbor_id) == lane.id
                assert np.allclose(mine, neighbour.right_boundary if side == "left" else neighbour.left_boundary, atol=1e-9)
    # every divider is a boundary that two neighbouring lanes share
    shared = MultiLineString([lane.left_boundary for lane in world.lanes if lane.left_neighbor_id is not None]
                             + [lane.right_boundary for lane in world.lanes if lane.right_neighbor_id is not None])
    for divider in world.dividers:
        assert shapely.distance(shapely.points(divider.points), shared).max() < 1e-6
    # surfaces: AV2 needs simple polygons; lanes lie on the drivable area
    assert all(Polygon(p.polygon).is_valid and Polygon(p.polygon).exterior.is_ccw for p in world.patches)
    lanes = shapely.union_all([Polygon(lane.polygon).buffer(0) for lane in world.lanes])
    assert lanes.difference(world.drivable_area).area < 0.1
    for crosswalk in world.crosswalks:
        assert world.drivable_area.buffer(0.01).contains(Polygon(crosswalk.polygon))
        assert np.min(np.linalg.norm(world.junction_centers - crosswalk.polygon.mean(axis=0), axis=1)) < 60.0


def test_divider_paint_follows_the_dash_pattern(world):
    for divider in world.dividers:
        length = LineString(divider.points).length
        intervals = divider.paint_intervals_s
        assert np.all(intervals[:, 0] >= 0) and np.all(intervals[:, 1] <= length + 1e-6)
        if divider.mark in (MarkType.DASHED_WHITE, MarkType.DASHED_YELLOW):
            assert np.allclose(np.diff(intervals[:, 0]), 9.0)  # 3 m dash, 6 m gap
            assert np.all(intervals[:-1, 1] - intervals[:-1, 0] == pytest.approx(3.0))
        else:
            assert len(intervals) == 1
        # no paint across the crosswalks at either end
        ends = [Point(divider.points[0]), Point(divider.points[-1])]
        near = [c for c in world.crosswalks if any(Polygon(c.polygon).distance(e) < 6.0 for e in ends)]
        line = LineString(divider.points)
        for u0, u1 in intervals:
            for crossing in near:
                piece = shapely.ops.substring(line, u0, u1)
                assert piece.intersection(Polygon(crossing.polygon)).length < 1e-6


@pytest.mark.parametrize("kwargs, message", [
    (dict(lanes_per_direction=(0, 2)), "at least 1 lane"),
    (dict(lanes_per_direction=(1, 4)), "lanes_per_direction"),
    (dict(grid_shape=(2, 2)), "3x2"),
    (dict(n_roundabouts=5), "n_roundabouts"),
    (dict(block_size_m=(50.0, 80.0)), "block_size_m"),
    (dict(p_median=1.5), "probability"),
    (dict(grid_shape=(30, 3)), "square km"),
])
def test_impossible_parameters_are_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        WorldConfig(**kwargs)
