"""Contours of hand-made polygons against the ROI (boundary rings, ped-crossing outlines)."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import GeometryCollection, LinearRing, LineString, MultiLineString, MultiPolygon, Point, Polygon, box

from histrackmap.datasets import contours
from histrackmap.types import Roi

ROI = Roi(60.0, 30.0)


def signed_area(coords: np.ndarray) -> float:
    x, y = coords[:, 0], coords[:, 1]
    return 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))


def test_roi_box_and_margin():
    assert contours.roi_box(ROI).bounds == (-30.0, -15.0, 30.0, 15.0)
    assert contours.roi_box(ROI, 0.2).bounds == pytest.approx((-29.8, -14.8, 29.8, 14.8))
    with pytest.raises(ValueError):
        contours.roi_box(ROI, 15.0)


def test_line_parts_keeps_lines_in_order_and_drops_points_and_empties():
    a, b, c = LineString([(0, 0), (1, 0)]), LineString([(2, 0), (3, 0)]), LineString([(4, 0), (5, 1)])
    nested = GeometryCollection([Point(9, 9), a, MultiLineString([b, c]), LineString()])
    assert [line.coords[:] for line in contours.line_parts(nested)] == [a.coords[:], b.coords[:], c.coords[:]]
    assert contours.line_parts(a.intersection(box(10, 10, 11, 11))) == []  # empty
    assert contours.line_parts(Point(0, 0)) == []


def test_boundary_of_area_inside_the_roi_is_one_closed_clockwise_ring():
    square = box(-5, -5, 5, 5)  # shapely's box is counter-clockwise
    (line,) = contours.boundary_contours(square, ROI)
    coords = np.asarray(line.coords)
    assert np.array_equal(coords[0], coords[-1])
    assert signed_area(coords) == pytest.approx(-100.0)  # clockwise: drivable area on the right
    assert {tuple(p) for p in coords} == {(-5.0, -5.0), (-5.0, 5.0), (5.0, 5.0), (5.0, -5.0)}


def test_boundary_cut_by_the_shrunk_roi_keeps_clockwise_order():
    # a road from x = 10 to beyond the ROI front edge, y in [-4, 4]
    road = box(10, -4, 40, 4)
    (line,) = contours.boundary_contours(road, ROI)
    coords = np.asarray(line.coords)
    # clockwise around the area (y up): in along the bottom edge heading -x, up the rear edge,
    # out along the top edge; the area always on the right
    np.testing.assert_allclose(coords, [[29.8, -4.0], [10.0, -4.0], [10.0, 4.0], [29.8, 4.0]])


def test_boundary_hole_is_counter_clockwise_and_exteriors_come_first():
    outer = [(-20, -10), (20, -10), (20, 10), (-20, 10)]
    hole = [(-2, -2), (-2, 2), (2, 2), (2, -2)]  # given clockwise
    area = MultiPolygon([Polygon(outer, [hole]), box(22, -3, 25, 3)])
    lines = contours.boundary_contours(area, ROI)
    assert len(lines) == 3
    areas = [signed_area(np.asarray(line.coords)) for line in lines]
    assert areas[0] == pytest.approx(-40 * 20)  # first exterior, clockwise
    assert areas[1] == pytest.approx(-3 * 6)  # second exterior, clockwise
    assert areas[2] == pytest.approx(4 * 4)  # the hole, counter-clockwise, last


def test_boundary_ring_crossing_the_roi_twice_gives_two_lines():
    # a U-shaped area leaving through the left edge twice
    u_shape = Polygon([(-40, -10), (0, -10), (0, 10), (-40, 10), (-40, 6), (-4, 6), (-4, -6), (-40, -6)])
    lines = contours.boundary_contours(u_shape, ROI)
    assert len(lines) == 2
    for line in lines:
        coords = np.asarray(line.coords)
        assert coords[0][0] == pytest.approx(-29.8) and coords[-1][0] == pytest.approx(-29.8)


def test_boundary_of_nothing_and_of_a_collection():
    assert contours.boundary_contours(GeometryCollection(), ROI) == []
    area = GeometryCollection([box(0, 0, 2, 2), box(100, 100, 101, 101)])
    lines = contours.boundary_contours(area, ROI)
    assert len(lines) == 1 and lines[0].length == pytest.approx(8.0)


def test_ped_crossing_inside_is_closed_counter_clockwise():
    clockwise = Polygon([(0, 0), (0, 3), (4, 3), (4, 0)])
    line = contours.ped_crossing_contour(clockwise, ROI)
    coords = np.asarray(line.coords)
    assert np.array_equal(coords[0], coords[-1]) and len(coords) == 5
    assert signed_area(coords) == pytest.approx(12.0)


def test_ped_crossing_cut_by_the_exact_roi_is_closed_along_the_edge():
    crossing = box(25, 10, 35, 14)  # sticks out through x = 30
    line = contours.ped_crossing_contour(crossing, ROI)
    coords = np.asarray(line.coords)
    assert np.array_equal(coords[0], coords[-1])
    assert coords[:, 0].max() == 30.0  # the exact ROI, not the shrunk one
    assert signed_area(coords) == pytest.approx(5 * 4)


def test_ped_crossing_in_two_pieces_is_concatenated_and_closed():
    # a U whose two arms leave the ROI through the top edge: the ring is cut into two pieces
    u_shape = Polygon([(0, 10), (10, 10), (10, 20), (8, 20), (8, 12), (2, 12), (2, 20), (0, 20)])
    line = contours.ped_crossing_contour(u_shape, ROI)
    coords = np.asarray(line.coords)
    assert np.array_equal(coords[0], coords[-1])
    assert coords[:, 1].max() == 15.0
    # the closed outline encloses the clipped area (2 + 2 arms of 3 m plus the 10 x 2 base)
    assert Polygon(coords).area == pytest.approx(2 * 2 * 3 + 10 * 2)


# A 5 m x 5 m crossing in the ROI's corner (-30, 15), as the patch clip leaves it: two edges on the
# ROI edges, moved into the frame with rounding, so they lie a hair (HAIR) inside or outside.
HAIR = 1e-13


def _corner_square(dx_corner: float, dy_corner: float, dx_left: float | None = None,
                   dy_top: float | None = None) -> Polygon:
    """Corner (-30 - dx, 15 + dy), then along the top edge to (-25, 15 + dy_top), down to (-25, 10), back
    along the left edge from (-30 - dx_left, 10); dx, dy > 0 put the vertex outside the ROI."""
    dx_left = dx_corner if dx_left is None else dx_left
    dy_top = dy_corner if dy_top is None else dy_top
    return Polygon([(-30 - dx_corner, 15 + dy_corner), (-25, 15 + dy_top), (-25, 10), (-30 - dx_left, 10)])


def _has_corner(coords: np.ndarray) -> bool:
    return bool(np.any(np.all(np.abs(coords - [-30.0, 15.0]) < 1e-9, axis=1)))


@pytest.mark.parametrize("dx, dy", [(-HAIR, -HAIR), (HAIR, -HAIR), (-HAIR, HAIR)],
                         ids=["both-inside", "left-edge-outside", "top-edge-outside"])
def test_ped_crossing_keeps_the_roi_corner_when_one_edge_is_inside(dx, dy):
    # one edge outside is cut away, but the closing chord runs along it: the whole square comes back
    coords = np.asarray(contours.ped_crossing_contour(_corner_square(dx, dy), ROI, min_area_m2=0.0).coords)
    assert _has_corner(coords)
    assert Polygon(coords).area == pytest.approx(25.0, abs=1e-9)


def test_ped_crossing_drops_the_roi_corner_when_both_edges_are_outside():
    # both edges a hair outside: the counter-clockwise ring (corner, (-30, 10), (-25, 10), (-25, 15)) keeps
    # only (-30, 10) -> (-25, 10) -> (-25, 15) and the closing chord joins (-25, 15) back to (-30, 10):
    # a triangle of 12.5 m^2, the corner gone (MapTracker's rule)
    coords = np.asarray(contours.ped_crossing_contour(_corner_square(HAIR, HAIR), ROI, min_area_m2=0.0).coords)
    assert not _has_corner(coords)
    np.testing.assert_allclose(coords, [[-30, 10], [-25, 10], [-25, 15], [-30, 10]], atol=1e-9)
    assert signed_area(coords) == pytest.approx(12.5)


@pytest.mark.parametrize("start", [0, 1, 2, 3])
def test_ped_crossing_edges_tilted_across_the_roi_edge_cut_a_chord(start):
    # corner a hair outside on both axes, its neighbours a hair inside: each edge crosses the ROI edge
    # half way, at (-27.5, 15) and (-30, 12.5); the chord between them cuts a 2.5 m x 2.5 m triangle
    # off the corner, whichever vertex the ring starts at
    square = _corner_square(HAIR, HAIR, dx_left=-HAIR, dy_top=-HAIR)
    ring = np.asarray(square.exterior.coords)[:-1]
    polygon = Polygon(np.roll(ring, -start, axis=0))
    coords = np.asarray(contours.ped_crossing_contour(polygon, ROI, min_area_m2=0.0).coords)
    assert not _has_corner(coords) and np.array_equal(coords[0], coords[-1])
    assert Polygon(coords).area == pytest.approx(25.0 - 2.5 * 2.5 / 2)
    assert {tuple(np.round(c, 9)) for c in coords} == {(-27.5, 15.0), (-25.0, 15.0), (-25.0, 10.0), (-30.0, 10.0),
                                                        (-30.0, 12.5)}


def test_ped_crossing_small_outside_or_empty_is_dropped():
    assert contours.ped_crossing_contour(box(0, 0, 0.9, 1.0), ROI) is None  # 0.9 m²
    assert contours.ped_crossing_contour(box(0, 0, 0.9, 1.0), ROI, min_area_m2=0.5) is not None
    assert contours.ped_crossing_contour(box(40, 0, 45, 5), ROI) is None
    assert contours.ped_crossing_contour(Polygon(), ROI) is None
    # only touching the ROI edge: nothing inside
    assert contours.ped_crossing_contour(box(30, 0, 35, 5), ROI) is None


def test_cut_ring_drops_touch_points():
    ring = LinearRing([(29.8, -20), (40, -20), (40, 20), (29.8, 20), (29.8, 0.5), (29.0, 0), (29.8, -0.5)])
    lines = contours.cut_ring(ring, contours.roi_box(ROI, 0.2))
    assert len(lines) == 1 and all(line.geom_type == "LineString" for line in lines)
