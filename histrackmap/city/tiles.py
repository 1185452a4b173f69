"""Sparse rasterisation on G-mAP's global grid, tile by tile, so a city costs only its pixels.

The grid is `histrackmap.metrics.raster_global`'s: pixel (row, col) covers x in [col, col + 1) x
cell and y in [row, row + 1) x cell. A mask is the sorted array of its pixels' ids
`(row + OFFSET) * STRIDE + (col + OFFSET)` (sorted ids = row-major order). Work is done on one
`TILE_PX` square at a time: memory is one tile plus the pixels set, whatever the city's size, and
the result does not depend on the tiling (tested with two tile sizes):
- lines: every segment is first cut into pieces of at most `PIECE_PX` pixels, which OpenCV draws
  1 px wide (LINE_8, 8 fractional bits, as the scene's RasterGlobal) on a tile canvas with a
  `MARGIN_PX` border; a piece that touches the tile lies wholly on the canvas, so OpenCV never
  clips it (its clipping moves a line's pixels);
- polygons: a pixel is set when its centre lies in the polygon (boundary included, holes out),
  by `shapely.intersects_xy` on the tile's pixel centres inside the polygon's box.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.metrics.raster_global import farthest_point_sampling

FloatArray = NDArray[np.float64]
IdArray = NDArray[np.int64]

TILE_PX = 1024
MARGIN_PX = 8
PIECE_PX = 4.0
OFFSET = 1 << 30  # rows / cols shifted by this: a city within +-1.6e8 m of its origin at 0.15 m
STRIDE = 1 << 31
_SHIFT = 8


@dataclass(frozen=True, eq=False)
class SparseMask:
    """A mask as sorted unique pixel ids on the global grid."""

    ids: IdArray
    cell_m: float

    @property
    def area_px(self) -> int:
        return len(self.ids)

    def box(self) -> FloatArray:
        """(x_lo, y_lo, x_hi, y_hi) of the set pixels' centres; all inf for an empty mask."""
        if not self.area_px:
            return np.full(4, np.inf)
        centres = self.pixel_centres()
        return np.concatenate([centres.min(axis=0), centres.max(axis=0)])

    def pixel_centres(self) -> FloatArray:
        """(N, 2) x, y of the set pixels, row-major order (ids are sorted by row, then column)."""
        rows = self.ids // STRIDE - OFFSET
        cols = self.ids % STRIDE - OFFSET
        return np.stack([(cols + 0.5) * self.cell_m, (rows + 0.5) * self.cell_m], axis=1)


def _ids(rows: NDArray[np.int64], cols: NDArray[np.int64]) -> IdArray:
    return (rows.astype(np.int64) + OFFSET) * STRIDE + (cols.astype(np.int64) + OFFSET)


def subdivide(polyline: FloatArray, max_step_m: float) -> FloatArray:
    """The polyline with every segment cut into equal pieces of at most `max_step_m` (vertices kept)."""
    step = np.diff(polyline, axis=0)
    n = np.maximum(1, np.ceil(np.hypot(step[:, 0], step[:, 1]) / max_step_m).astype(np.int64))
    owner = np.repeat(np.arange(len(step)), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    return np.concatenate([polyline[owner] + t[:, None] * step[owner], polyline[-1:]])


def draw_lines(polylines: list[FloatArray], cell_m: float, *, tile_px: int = TILE_PX) -> SparseMask:
    """The OR of the polylines drawn 1 px wide, as a sparse mask. Each tile's canvas covers only
    the tile's part of the polylines' box (plus the margin)."""
    pieces = [subdivide(np.asarray(p, dtype=np.float64).reshape(-1, 2), PIECE_PX * cell_m) for p in polylines if len(p)]
    if not pieces:
        return SparseMask(np.zeros(0, dtype=np.int64), cell_m)
    starts = np.concatenate([p[:-1] if len(p) > 1 else p for p in pieces]) / cell_m - 0.5
    ends = np.concatenate([p[1:] if len(p) > 1 else p for p in pieces]) / cell_m - 0.5
    lo, hi = np.minimum(starts, ends), np.maximum(starts, ends)  # segment boxes in pixel units (col, row)
    c_lo, r_lo = np.floor(lo.min(axis=0)).astype(np.int64) - 1
    c_hi, r_hi = np.ceil(hi.max(axis=0)).astype(np.int64) + 1
    fixed_start = np.round(starts * (1 << _SHIFT)).astype(np.int64)
    fixed_end = np.round(ends * (1 << _SHIFT)).astype(np.int64)
    found = []
    for row0 in range(int(r_lo - r_lo % tile_px), int(r_hi) + 1, tile_px):
        for col0 in range(int(c_lo - c_lo % tile_px), int(c_hi) + 1, tile_px):
            # the core: this tile's part of the box; a segment touching it lies within the margin
            a_r, b_r = max(row0, int(r_lo)), min(row0 + tile_px, int(r_hi) + 1)
            a_c, b_c = max(col0, int(c_lo)), min(col0 + tile_px, int(c_hi) + 1)
            touch = (hi[:, 0] >= a_c - 1) & (lo[:, 0] <= b_c) & (hi[:, 1] >= a_r - 1) & (lo[:, 1] <= b_r)
            if not touch.any():
                continue
            r0, c0 = a_r - MARGIN_PX, a_c - MARGIN_PX
            canvas = np.zeros((b_r - a_r + 2 * MARGIN_PX, b_c - a_c + 2 * MARGIN_PX), dtype=np.uint8)
            offset = np.array([c0, r0], dtype=np.int64) << _SHIFT
            segments = np.stack([fixed_start[touch] - offset, fixed_end[touch] - offset], axis=1)
            cv2.polylines(canvas, list(segments.astype(np.int32).reshape(-1, 2, 1, 2)), False, 1, thickness=1,
                          lineType=cv2.LINE_8, shift=_SHIFT)
            rows, cols = np.nonzero(canvas[MARGIN_PX:MARGIN_PX + b_r - a_r, MARGIN_PX:MARGIN_PX + b_c - a_c])
            found.append(_ids(rows + a_r, cols + a_c))
    ids = np.unique(np.concatenate(found)) if found else np.zeros(0, dtype=np.int64)
    return SparseMask(ids, cell_m)


def fill_polygon(polygon: shapely.Geometry, cell_m: float, *, tile_px: int = TILE_PX) -> SparseMask:
    """The pixels whose centre lies in the (Multi)Polygon (boundary included, holes excluded)."""
    if polygon.is_empty:
        return SparseMask(np.zeros(0, dtype=np.int64), cell_m)
    shapely.prepare(polygon)
    x_lo, y_lo, x_hi, y_hi = shapely.bounds(polygon)
    c_lo, c_hi = int(np.floor(x_lo / cell_m - 0.5)), int(np.ceil(x_hi / cell_m - 0.5))
    r_lo, r_hi = int(np.floor(y_lo / cell_m - 0.5)), int(np.ceil(y_hi / cell_m - 0.5))
    found = []
    for row0 in range(r_lo - (r_lo % tile_px), r_hi + 1, tile_px):
        for col0 in range(c_lo - (c_lo % tile_px), c_hi + 1, tile_px):
            rows = np.arange(max(row0, r_lo), min(row0 + tile_px, r_hi + 1))
            cols = np.arange(max(col0, c_lo), min(col0 + tile_px, c_hi + 1))
            if not len(rows) or not len(cols):
                continue
            rr, cc = np.meshgrid(rows, cols, indexing="ij")
            inside = shapely.intersects_xy(polygon, (cc.ravel() + 0.5) * cell_m, (rr.ravel() + 0.5) * cell_m)
            found.append(_ids(rr.ravel()[inside], cc.ravel()[inside]))
    ids = np.unique(np.concatenate(found)) if found else np.zeros(0, dtype=np.int64)
    return SparseMask(ids, cell_m)


def geometry_mask(geometry: shapely.Geometry, cell_m: float, *, filled: bool) -> SparseMask:
    """A (Multi)LineString drawn 1 px wide, or a (Multi)Polygon filled."""
    if filled:
        return fill_polygon(geometry, cell_m)
    return draw_lines([shapely.get_coordinates(p) for p in shapely.get_parts(geometry) if not p.is_empty], cell_m)


def sparse_iou(a: SparseMask, b: SparseMask) -> float:
    inter = len(np.intersect1d(a.ids, b.ids, assume_unique=True))
    union = a.area_px + b.area_px - inter
    return inter / union if union > 0 else 0.0


def fps_points(mask: SparseMask, k: int) -> FloatArray:
    """G-mAP's K points of a line mask: farthest point sampling from the first pixel (row-major)."""
    return farthest_point_sampling(mask.pixel_centres(), k)
