"""The rigid warp of history maps, checked against positions computed by hand."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from histrackmap.geometry.raster import BevGrid, rasterize_polylines
from histrackmap.geometry.se3 import inverse_se3, se2_matrix, transform_points_2d
from histrackmap.tracking.history_maps import HistoryMaps, warp_maps

GRID = BevGrid()


def _motion(yaw_rad: float, tx_m: float, ty_m: float) -> np.ndarray:
    """inv(local2global_t) @ local2global_{t-1} for local2global_{t-1} = I, local2global_t = se2(...)."""
    return inverse_se3(se2_matrix(yaw_rad, tx_m, ty_m))


def test_quarter_turn_lands_on_the_column_computed_by_hand():
    # Divider (0, 3) -> (10, 3) in frame t-1. The ego moves to (5, 2) and turns 90 deg left, so in
    # frame t a point (x, y) is at R(-90) @ ((x, y) - (5, 2)) = (y - 2, 5 - x): the divider becomes the
    # segment x = 1, y in [-5, 5]: column (1 + 30) / 0.6 - 0.5 = 51.2 -> 51, rows
    # (-5 + 15) / 0.6 - 0.5 = 16.2 -> 16 to (5 + 15) / 0.6 - 0.5 = 32.8 -> 33.
    drawn = rasterize_polylines(GRID, [np.array([[0.0, 3.0], [10.0, 3.0]])], thickness_px=2)
    maps = np.ascontiguousarray(np.moveaxis(drawn, 0, 2).astype(np.float32))
    warped = warp_maps(GRID, maps, _motion(np.pi / 2, 5.0, 2.0))[:, :, 0]
    strong = warped > 0.5
    rows = np.flatnonzero(strong.any(axis=1))
    assert abs(rows.min() - 16) <= 1 and abs(rows.max() - 33) <= 1
    peak_cols = np.argmax(warped[rows], axis=1)
    assert np.all(np.abs(peak_cols - 51) <= 1)
    assert set(np.flatnonzero(strong.any(axis=0))) <= {49, 50, 51, 52, 53}


@pytest.mark.parametrize("yaw_deg, tx, ty", [(30.0, 4.0, 1.0), (-12.5, 2.3, -0.7), (0.0, 0.35, 0.0)])
def test_warped_map_lies_within_one_cell_of_the_moved_polyline(yaw_deg, tx, ty):
    polyline = np.array([[-20.0, -6.0], [-5.0, 2.0], [8.0, 3.5], [22.0, 10.0]])
    motion = _motion(np.deg2rad(yaw_deg), tx, ty)
    drawn = rasterize_polylines(GRID, [polyline], thickness_px=1)
    maps = np.ascontiguousarray(np.moveaxis(drawn, 0, 2).astype(np.float32))
    warped = warp_maps(GRID, maps, motion)[:, :, 0]
    # The polyline moved by hand, rasterised in the new frame: the expected cells.
    expected = rasterize_polylines(GRID, [transform_points_2d(motion, polyline)], thickness_px=1)[0]
    cells_from_expected = distance_transform_edt(expected == 0)
    lit = warped > 0.25
    assert lit.sum() > 0.5 * expected.sum()
    assert cells_from_expected[lit].max() <= 1.5  # every lit cell within one cell (diagonal allowed)


def test_warp_handles_many_maps_at_once_and_empty_stacks():
    rng = np.random.default_rng(0)
    maps = rng.random((50, 100, 600)).astype(np.float32)  # more than cv2's 512 channels per call
    motion = _motion(0.1, 1.0, -0.5)
    warped = warp_maps(GRID, maps, motion)
    single = warp_maps(GRID, np.ascontiguousarray(maps[:, :, 555:556]), motion)
    np.testing.assert_array_equal(warped[:, :, 555], single[:, :, 0])
    assert warp_maps(GRID, np.zeros((50, 100, 0), np.float32), motion).shape == (50, 100, 0)


def test_identity_motion_keeps_the_maps_exactly():
    rng = np.random.default_rng(1)
    maps = rng.random((50, 100, 7)).astype(np.float32)
    np.testing.assert_array_equal(warp_maps(GRID, maps, np.eye(4)), maps)


def test_slots_update_max_of_decayed_map_and_value_and_are_reused():
    history = HistoryMaps(GRID)
    line = rasterize_polylines(GRID, [np.array([[-10.0, 0.3], [10.0, 0.3]])])[0]
    cells = np.flatnonzero(line)
    (slot,) = history.allocate(1)
    history.max_update(cells, np.full(len(cells), slot), np.full(len(cells), 0.8, np.float32))
    history.decay(0.95)  # 0.76
    history.max_update(cells, np.full(len(cells), slot), np.full(len(cells), 0.6, np.float32))
    assert history.gather(np.array([slot]))[0].max() == pytest.approx(0.76, abs=1e-6)
    history.max_update(cells, np.full(len(cells), slot), np.full(len(cells), 0.9, np.float32))
    assert history.gather(np.array([slot]))[0].max() == pytest.approx(0.9, abs=1e-6)
    above = history.above(0.5)
    assert above.shape == (5000, history.capacity) and above.sum() == line.sum()
    # Released slots are zeroed and handed out again.
    history.release(np.array([slot]))
    assert len(history) == 0 and history.flat.max() == 0.0
    assert history.allocate(1).tolist() == [slot]


def test_capacity_grows_and_compacts_keeping_the_maps():
    history = HistoryMaps(GRID)
    slots = history.allocate(100)
    assert history.capacity >= 100 and len(set(slots.tolist())) == 100
    rng = np.random.default_rng(2)
    history.flat[:, slots] = rng.random((5000, 100)).astype(np.float32)
    survivors = slots[[3, 50, 97]]
    before = history.gather(survivors)
    history.release(np.setdiff1d(slots, survivors))
    moved = history.compact(survivors)
    assert moved is not None and history.capacity < 100
    np.testing.assert_array_equal(history.gather(moved), before)
