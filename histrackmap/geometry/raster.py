"""The BEV grid and cv2 rasterisation of metric polylines and polygons onto it.

Grid convention (shared by the tracker's history maps, the model's BEV features and anything else
that rasterises the local frame):

- the grid covers the ROI centred on the local frame origin (x forward, y left, metres);
- array index `[row, col]`: **columns run along x** (forward), **rows run along y** (left), both
  increasing with the coordinate: `col = (x + half_x) / cell - 0.5`, `row = (y + half_y) / cell - 0.5`
  (continuous pixel coordinates, cell centres at integers, as cv2 uses them);
- 60x30 at 0.6 m gives `shape == (50, 100)` (height 50 rows along y, width 100 columns along x),
  MapTracker's `bev_h x bev_w`. Row 0 is the right edge (y = -15); shown as an image the map
  therefore appears mirrored top to bottom with respect to a y-up plot.

Rasterisation uses cv2 with `SUB_PIXEL_SHIFT` fractional bits, so a vertex lands within 1/16 of a
cell of its exact position; cv2 clips geometry that leaves the grid. Outputs are `uint8` masks of 0
and 1, one (H, W) plane per instance, stacked as (N, H, W). cv2's `thickness` t draws a line
2 * (t // 2) + 1 cells wide (1 -> 1 cell, 2 -> 3 cells, 3 -> 5 cells).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from histrackmap.types import ROI_60X30, Roi

FloatArray = NDArray[np.float64]
MaskStack = NDArray[np.uint8]

SUB_PIXEL_SHIFT = 4
"""Fractional bits passed to cv2 drawing calls (1/16 pixel vertex precision)."""
_SCALE = float(1 << SUB_PIXEL_SHIFT)


@dataclass(frozen=True)
class BevGrid:
    """A regular grid over the ROI. `height` rows along y, `width` columns along x."""

    roi: Roi = ROI_60X30
    cell_m: float = 0.6

    def __post_init__(self) -> None:
        if not self.cell_m > 0:
            raise ValueError(f"BevGrid.cell_m must be positive, got {self.cell_m}")
        for name, extent in (("x", self.roi.x_extent_m), ("y", self.roi.y_extent_m)):
            if not _whole_cells(extent, self.cell_m):
                raise ValueError(
                    f"BevGrid: ROI {name} extent {extent} m is not a whole number of {self.cell_m} m cells")

    @classmethod
    def for_roi(cls, roi: Roi) -> "BevGrid":
        """MapTracker's BEV grid for a ROI: 0.6 m cells for 60x30 (50x100), 0.5 m for 100x50 (100x200).

        (100 m is not a whole number of 0.6 m cells.) Any ROI gets 0.6 m cells when its extents allow
        it, else 0.5 m.
        """
        for cell_m in (0.6, 0.5):
            if _whole_cells(roi.x_extent_m, cell_m) and _whole_cells(roi.y_extent_m, cell_m):
                return cls(roi, cell_m)
        raise ValueError(f"BevGrid.for_roi: no 0.6 m or 0.5 m grid fits the ROI {roi.name}; give cell_m explicitly")

    @property
    def width(self) -> int:
        """Number of columns (along x, forward)."""
        return int(round(self.roi.x_extent_m / self.cell_m))

    @property
    def height(self) -> int:
        """Number of rows (along y, left)."""
        return int(round(self.roi.y_extent_m / self.cell_m))

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) = (rows along y, columns along x)."""
        return (self.height, self.width)

    @property
    def num_cells(self) -> int:
        return self.height * self.width

    def pixel_SE2_local(self) -> FloatArray:
        """3x3 affine map from local metres (x, y, 1) to continuous pixel coordinates (col, row, 1)."""
        scale = 1.0 / self.cell_m
        return np.array([
            [scale, 0.0, self.roi.half_x_m * scale - 0.5],
            [0.0, scale, self.roi.half_y_m * scale - 0.5],
            [0.0, 0.0, 1.0],
        ])

    def local_SE2_pixel(self) -> FloatArray:
        """Inverse of `pixel_SE2_local`: pixel (col, row, 1) to local metres (x, y, 1)."""
        return np.array([
            [self.cell_m, 0.0, (0.5 * self.cell_m) - self.roi.half_x_m],
            [0.0, self.cell_m, (0.5 * self.cell_m) - self.roi.half_y_m],
            [0.0, 0.0, 1.0],
        ])

    def pixels_from_local(self, points_xy: FloatArray) -> FloatArray:
        """(..., 2) local metres -> (..., 2) continuous pixel coordinates (col, row)."""
        points_xy = np.asarray(points_xy, dtype=np.float64)
        out = np.empty_like(points_xy)
        out[..., 0] = (points_xy[..., 0] + self.roi.half_x_m) / self.cell_m - 0.5
        out[..., 1] = (points_xy[..., 1] + self.roi.half_y_m) / self.cell_m - 0.5
        return out

    def local_from_pixels(self, pixels_cr: FloatArray) -> FloatArray:
        """(..., 2) pixel coordinates (col, row) -> (..., 2) local metres (x, y)."""
        pixels_cr = np.asarray(pixels_cr, dtype=np.float64)
        out = np.empty_like(pixels_cr)
        out[..., 0] = (pixels_cr[..., 0] + 0.5) * self.cell_m - self.roi.half_x_m
        out[..., 1] = (pixels_cr[..., 1] + 0.5) * self.cell_m - self.roi.half_y_m
        return out

    def cell_centres_local(self) -> FloatArray:
        """(H, W, 2) local (x, y) of every cell centre."""
        rows, cols = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        return self.local_from_pixels(np.stack([cols, rows], axis=-1).astype(np.float64))

    def pixel_warp_matrix(self, target_SE3_source: FloatArray) -> FloatArray:
        """2x3 affine taking source-grid pixels to target-grid pixels for a rigid motion of the frame.

        `target_SE3_source` (4x4) maps source local coordinates into target local coordinates
        (for the tracker: `inv(local2global_t) @ local2global_{t-1}`). Only its planar part is used
        (the 2x2 block and the x-y translation, as `se3.transform_points_2d` at z = 0).
        Use with `cv2.warpAffine(..., flags=INTER_LINEAR)` (no WARP_INVERSE_MAP).
        """
        planar = np.eye(3)
        planar[:2, :2] = target_SE3_source[:2, :2]
        planar[:2, 2] = target_SE3_source[:2, 3]
        return (self.pixel_SE2_local() @ planar @ self.local_SE2_pixel())[:2]


def _whole_cells(extent_m: float, cell_m: float) -> bool:
    cells = extent_m / cell_m
    return abs(cells - round(cells)) <= 1e-6 and round(cells) >= 1


def _fixed_point(grid: BevGrid, points_xy: FloatArray) -> NDArray[np.int32]:
    pixels = grid.pixels_from_local(points_xy) * _SCALE
    # Far-away vertices are clamped to a large box around the grid so the int32 cast cannot
    # overflow; cv2 clips the (rare) segments that reach that far.
    limit = 64.0 * max(grid.width, grid.height) * _SCALE
    return np.round(np.clip(pixels, -limit, limit)).astype(np.int32)


def _as_closed_flags(closed: bool | Sequence[bool] | NDArray[np.bool_], count: int) -> NDArray[np.bool_]:
    flags = np.broadcast_to(np.asarray(closed, dtype=bool), (count,))
    return flags


def rasterize_polylines_flat(
    grid: BevGrid,
    flat_xy: FloatArray,
    offsets: NDArray[np.int64],
    *,
    thickness_px: int = 1,
    closed: bool | Sequence[bool] | NDArray[np.bool_] = False,
    out: MaskStack | None = None,
) -> MaskStack:
    """One (H, W) 0/1 mask per polyline; polyline i is `flat_xy[offsets[i]:offsets[i+1]]` (metres).

    `closed` (one flag or one per polyline) also draws the segment from the last point back to the
    first (a polygon's outline). `out`, if given, must be a zeroed (N, H, W) uint8 array.
    """
    if thickness_px < 1:
        raise ValueError(f"thickness_px must be >= 1, got {thickness_px}")
    count = len(offsets) - 1
    if out is None:
        out = np.zeros((count, grid.height, grid.width), dtype=np.uint8)
    elif out.shape != (count, grid.height, grid.width) or out.dtype != np.uint8:
        raise ValueError(f"out must be uint8 of shape {(count, grid.height, grid.width)}, got {out.dtype} {out.shape}")
    if count == 0:
        return out
    fixed = _fixed_point(grid, flat_xy)
    flags = _as_closed_flags(closed, count)
    bounds = np.asarray(offsets, dtype=np.int64)
    for index in range(count):
        start, stop = bounds[index], bounds[index + 1]
        if stop <= start:
            continue
        cv2.polylines(out[index], [fixed[start:stop]], bool(flags[index]), 1, thickness=thickness_px,
                      lineType=cv2.LINE_8, shift=SUB_PIXEL_SHIFT)
    return out


def rasterize_polylines(
    grid: BevGrid,
    polylines: Sequence[FloatArray],
    *,
    thickness_px: int = 1,
    closed: bool | Sequence[bool] | NDArray[np.bool_] = False,
) -> MaskStack:
    """(N, H, W) 0/1 masks, one per (n_i, 2) metric polyline. See `rasterize_polylines_flat`."""
    flat, offsets = _flatten(polylines)
    return rasterize_polylines_flat(grid, flat, offsets, thickness_px=thickness_px, closed=closed)


def rasterize_polygons(
    grid: BevGrid,
    exteriors: Sequence[FloatArray],
    holes: Sequence[Sequence[FloatArray]] | None = None,
) -> MaskStack:
    """(N, H, W) 0/1 masks of filled polygons (cells whose centre is inside, cv2's rule).

    `exteriors[i]` is polygon i's outer ring (n, 2) in metres (closing point optional);
    `holes[i]`, if given, its interior rings, cleared after filling.
    """
    count = len(exteriors)
    out = np.zeros((count, grid.height, grid.width), dtype=np.uint8)
    if holes is not None and len(holes) != count:
        raise ValueError(f"holes must have one entry per polygon ({count}), got {len(holes)}")
    for index in range(count):
        ring = np.asarray(exteriors[index], dtype=np.float64).reshape(-1, 2)
        if len(ring) < 3:
            raise ValueError(f"polygon {index}: an exterior ring needs at least 3 points, got {len(ring)}")
        cv2.fillPoly(out[index], [_fixed_point(grid, ring)], 1, lineType=cv2.LINE_8, shift=SUB_PIXEL_SHIFT)
        if holes is not None and len(holes[index]):
            rings = [_fixed_point(grid, np.asarray(h, dtype=np.float64).reshape(-1, 2)) for h in holes[index]]
            cv2.fillPoly(out[index], rings, 0, lineType=cv2.LINE_8, shift=SUB_PIXEL_SHIFT)
    return out


def rasterize_union(
    grid: BevGrid,
    polylines: Sequence[FloatArray],
    *,
    thickness_px: int = 1,
    closed: bool = False,
) -> NDArray[np.uint8]:
    """One (H, W) 0/1 mask with every polyline drawn (e.g. a per-class semantic mask)."""
    canvas = np.zeros(grid.shape, dtype=np.uint8)
    if len(polylines):
        cv2.polylines(canvas, [_fixed_point(grid, np.asarray(p, dtype=np.float64).reshape(-1, 2)) for p in polylines],
                      closed, 1, thickness=thickness_px, lineType=cv2.LINE_8, shift=SUB_PIXEL_SHIFT)
    return canvas


def _flatten(polylines: Sequence[FloatArray]) -> tuple[FloatArray, NDArray[np.int64]]:
    if len(polylines) == 0:
        return np.zeros((0, 2)), np.zeros(1, dtype=np.int64)
    arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines]
    counts = np.fromiter((len(a) for a in arrays), dtype=np.int64, count=len(arrays))
    return np.concatenate(arrays, axis=0), np.concatenate([[0], np.cumsum(counts)])
