"""BEV grid conventions and cv2 rasterisation, checked against cells worked out by hand."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from histrackmap.geometry.raster import (
    BevGrid, rasterize_polygons, rasterize_polylines, rasterize_polylines_flat, rasterize_union,
)
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.types import ROI_100X50, Roi

GRID = BevGrid()


def test_default_grid_is_maptrackers_50_by_100():
    assert GRID.shape == (50, 100)
    assert (GRID.height, GRID.width, GRID.num_cells) == (50, 100, 5000)
    assert BevGrid.for_roi(Roi()).cell_m == 0.6
    big = BevGrid.for_roi(ROI_100X50)
    assert (big.cell_m, big.shape) == (0.5, (100, 200))


def test_grid_rejects_a_cell_that_does_not_tile_the_roi():
    with pytest.raises(ValueError, match="whole number"):
        BevGrid(ROI_100X50, 0.6)
    with pytest.raises(ValueError, match="positive"):
        BevGrid(Roi(), 0.0)


def test_pixel_coordinates_of_cell_centres_and_corners():
    # The first cell centre is half a cell in from the (-30, -15) corner; x picks the column.
    pixels = GRID.pixels_from_local(np.array([[-29.7, -14.7], [0.0, 0.0], [29.7, 14.7], [-30.0, -15.0]]))
    np.testing.assert_allclose(pixels, [[0.0, 0.0], [49.5, 24.5], [99.0, 49.0], [-0.5, -0.5]], atol=1e-12)
    back = GRID.local_from_pixels(pixels)
    np.testing.assert_allclose(back, [[-29.7, -14.7], [0.0, 0.0], [29.7, 14.7], [-30.0, -15.0]], atol=1e-12)
    centres = GRID.cell_centres_local()
    assert centres.shape == (50, 100, 2)
    np.testing.assert_allclose(centres[3, 7], [-30 + 7.5 * 0.6, -15 + 3.5 * 0.6])
    np.testing.assert_allclose(GRID.pixel_SE2_local() @ GRID.local_SE2_pixel(), np.eye(3), atol=1e-12)


def test_a_line_along_x_fills_exactly_one_row():
    # y = 0.3 is the centre line of row 25; the line runs far outside the grid at both ends (clipped).
    masks = rasterize_polylines(GRID, [np.array([[-100.0, 0.3], [100.0, 0.3]])])
    assert masks.shape == (1, 50, 100) and masks.dtype == np.uint8
    expected = np.zeros((50, 100), dtype=np.uint8)
    expected[25, :] = 1
    np.testing.assert_array_equal(masks[0], expected)


def test_a_line_along_y_fills_one_column_and_thickness_widens_it():
    # x = 6.3 is the centre of column (6.3 + 30) / 0.6 - 0.5 = 60.
    line = np.array([[6.3, -14.7], [6.3, 14.7]])
    thin = rasterize_polylines(GRID, [line])[0]
    assert set(np.flatnonzero(thin.any(axis=0))) == {60}
    assert thin[:, 60].sum() == 50
    # cv2's LINE_8 thickness t covers 2 * (t // 2) + 1 cells across: 2 -> 3 cells, 3 -> 5 cells.
    thick = rasterize_polylines(GRID, [line], thickness_px=2)[0]
    assert set(np.flatnonzero(thick.any(axis=0))) == {59, 60, 61}
    thicker = rasterize_polylines(GRID, [line], thickness_px=3)[0]
    assert set(np.flatnonzero(thicker.any(axis=0))) == {58, 59, 60, 61, 62}


def test_each_polyline_gets_its_own_plane_and_closed_draws_the_outline():
    square = np.array([[0.3, 0.3], [3.3, 0.3], [3.3, 3.3], [0.3, 3.3]])  # cell centres of cols 50..55, rows 25..30
    open_mask, closed_mask = rasterize_polylines(GRID, [square, square], closed=[False, True])
    # Open: three sides of the 6x6-cell square (6 + 6 + 6 cells, corners shared) = 16 cells.
    assert open_mask.sum() == 16
    # Closed: the full outline of a 6x6 block = 20 cells; nothing inside.
    assert closed_mask.sum() == 20
    assert closed_mask[26:30, 51:55].sum() == 0
    assert closed_mask[25, 50:56].all() and closed_mask[30, 50:56].all()


def test_flat_input_matches_list_input():
    rng = np.random.default_rng(3)
    lines = [rng.uniform([-30, -15], [30, 15], size=(n, 2)) for n in (2, 5, 9)]
    flat = np.concatenate(lines)
    offsets = np.array([0, 2, 7, 16])
    np.testing.assert_array_equal(
        rasterize_polylines(GRID, lines, thickness_px=2),
        rasterize_polylines_flat(GRID, flat, offsets, thickness_px=2),
    )
    assert rasterize_polylines(GRID, []).shape == (0, 50, 100)


def test_filled_polygon_covers_the_cells_whose_centres_are_inside():
    # Corners on cell centres: cols 50..59 (x 0.3..5.7) and rows 25..34 (y 0.3..5.7) -> 10 x 10 cells.
    ring = np.array([[0.3, 0.3], [5.7, 0.3], [5.7, 5.7], [0.3, 5.7]])
    hole = np.array([[2.1, 2.1], [3.9, 2.1], [3.9, 3.9], [2.1, 3.9]])  # cols 53..56, rows 28..31
    filled, holed = rasterize_polygons(GRID, [ring, ring], holes=[[], [hole]])
    expected = np.zeros((50, 100), dtype=np.uint8)
    expected[25:35, 50:60] = 1
    np.testing.assert_array_equal(filled, expected)
    # cv2 clears the hole including its outline: its 4 x 4 cells.
    assert holed.sum() == 100 - 16
    assert holed[28:32, 53:57].sum() == 0


def test_union_mask_is_the_or_of_the_planes():
    lines = [np.array([[-10.0, -5.0], [10.0, 5.0]]), np.array([[-20.0, 8.0], [25.0, 8.0]])]
    np.testing.assert_array_equal(rasterize_union(GRID, lines), rasterize_polylines(GRID, lines).max(axis=0))


def test_pixel_warp_matrix_moves_a_cell_by_the_rigid_motion():
    # A dot at local (6.3, 0.3) = pixel (col 60, row 25). The ego moves 3 m forward and turns 90 deg
    # left: in the new frame the dot sits at R(-90) @ ((6.3, 0.3) - (3, 0)) = (0.3, -3.3)
    # = pixel (col 50, row 19).
    source = np.zeros((50, 100), dtype=np.float32)
    source[25, 60] = 1.0
    local_t_SE3_local_prev = np.linalg.inv(se2_matrix(np.pi / 2, 3.0, 0.0))
    matrix = GRID.pixel_warp_matrix(local_t_SE3_local_prev)
    warped = cv2.warpAffine(source, matrix, (100, 50), flags=cv2.INTER_LINEAR)
    assert np.unravel_index(np.argmax(warped), warped.shape) == (19, 50)
    assert warped[19, 50] == pytest.approx(1.0, abs=1e-5)
