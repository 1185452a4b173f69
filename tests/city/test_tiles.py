"""Tiled sparse masks: the same pixels whatever the tiling, and what one big canvas draws."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from histrackmap.city.tiles import PIECE_PX, TILE_PX, draw_lines, fill_polygon, fps_points, sparse_iou, subdivide
from histrackmap.metrics.raster_global import draw_mask, farthest_point_sampling

CELL = 0.15
TILE = 256
SPAN = 2.5 * TILE * CELL  # crosses several tile borders both ways
RING = np.array([[-20.3, -7.1], [SPAN, 13.7], [SPAN - 40.0, SPAN * 0.8], [-20.3, -7.1]])


def _sorted(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort((points[:, 0], points[:, 1]))]


def test_lines_equal_one_canvas_and_any_tiling() -> None:
    tiled = draw_lines([RING], CELL, tile_px=TILE)
    assert TILE < TILE_PX
    big = draw_mask([subdivide(RING, PIECE_PX * CELL)], CELL, filled=False)
    assert tiled.area_px == big.area_px > 1500
    np.testing.assert_allclose(tiled.pixel_centres(), _sorted(big.pixel_centres()))
    np.testing.assert_array_equal(draw_lines([RING], CELL, tile_px=97).ids, tiled.ids)
    np.testing.assert_allclose(fps_points(tiled, 200), farthest_point_sampling(_sorted(big.pixel_centres()), 200))


def test_polygon_pixels_are_those_whose_centre_is_inside() -> None:
    polygon = shapely.Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], [[(4, 4), (6, 4), (6, 6), (4, 6)]])
    mask = fill_polygon(polygon, CELL)
    # pixel centres (k + 0.5) x 0.15 in [0, 10]: k = 0..66 (67 per axis); hole [4, 6]: k = 27..39 (13)
    assert mask.area_px == 67 * 67 - 13 * 13
    np.testing.assert_array_equal(fill_polygon(polygon, CELL, tile_px=7).ids, mask.ids)
    big = fill_polygon(shapely.Polygon(RING), CELL, tile_px=TILE)
    np.testing.assert_array_equal(fill_polygon(shapely.Polygon(RING), CELL, tile_px=97).ids, big.ids)
    moved = fill_polygon(shapely.affinity.translate(polygon, 2.0, 0.0), CELL)
    # moved: columns 13..79, hole columns 40..52; shared columns 13..66 (54) x 67 rows minus both holes
    # there (2 x 13 x 13): 3280 of 2 x 4320 - 3280
    assert sparse_iou(mask, moved) == pytest.approx(3280 / 5360)
