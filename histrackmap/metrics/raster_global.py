"""Masks on the scene's global grid (G-mAP's RasterGlobal): drawing, pixel centres, IoU, FPS.

The grid is anchored at the global origin: pixel (row, col) covers x in [col, col + 1) x cell and
y in [row, row + 1) x cell, rows along +y. A mask is stored as a crop (its offset on the grid and
a small uint8 array), so a scene hundreds of metres long costs only the instances' own pixels.
Drawing is OpenCV with sub-pixel coordinates (8 fractional bits): polylines 1 px wide (LINE_8),
polygons filled.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_SHIFT = 8
_MARGIN_PX = 2


@dataclass(frozen=True, eq=False)
class CropMask:
    """A binary mask on the global grid: `mask[r, c]` is grid pixel (row0 + r, col0 + c)."""

    row0: int
    col0: int
    mask: NDArray[np.uint8]
    cell_m: float

    @property
    def area_px(self) -> int:
        return int(np.count_nonzero(self.mask))

    def pixel_centres(self) -> FloatArray:
        """(N, 2) global x, y of the set pixels, in row-major order."""
        rows, cols = np.nonzero(self.mask)
        return np.stack([(self.col0 + cols + 0.5) * self.cell_m, (self.row0 + rows + 0.5) * self.cell_m], axis=1)


def mask_outlines(mask: CropMask, *, filled: bool, tolerance_px: float = 1.0) -> list[list[FloatArray]]:
    """The mask's outlines in global metres, through the centres of its border pixels, simplified
    to `tolerance_px`: a list of shapes, each [exterior ring, hole rings...] (holes only when
    `filled`; a line mask's outline runs along the line and back)."""
    mode = cv2.RETR_CCOMP if filled else cv2.RETR_EXTERNAL
    contours, hierarchy = cv2.findContours(np.ascontiguousarray(mask.mask), mode, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []

    def metres(contour: NDArray[np.int32]) -> FloatArray:
        pixels = cv2.approxPolyDP(contour, tolerance_px, True).reshape(-1, 2).astype(np.float64)
        return np.c_[(mask.col0 + pixels[:, 0] + 0.5) * mask.cell_m, (mask.row0 + pixels[:, 1] + 0.5) * mask.cell_m]

    parents = hierarchy[0][:, 3]
    shapes = {i: [metres(c)] for i, c in enumerate(contours) if parents[i] < 0}
    for i, contour in enumerate(contours):
        if parents[i] >= 0 and parents[i] in shapes:
            shapes[parents[i]].append(metres(contour))
    return [shapes[i] for i in sorted(shapes)]


def _window(rings: list[FloatArray], cell_m: float) -> tuple[int, int, int, int]:
    flat = np.concatenate(rings)
    col0 = int(np.floor(flat[:, 0].min() / cell_m)) - _MARGIN_PX
    row0 = int(np.floor(flat[:, 1].min() / cell_m)) - _MARGIN_PX
    col1 = int(np.floor(flat[:, 0].max() / cell_m)) + _MARGIN_PX
    row1 = int(np.floor(flat[:, 1].max() / cell_m)) + _MARGIN_PX
    return row0, col0, row1 - row0 + 1, col1 - col0 + 1


def _to_pixels(points: FloatArray, row0: int, col0: int, cell_m: float) -> NDArray[np.int32]:
    """Fixed-point pixel coordinates (x = column, y = row) with pixel centres on integers."""
    u = points[:, 0] / cell_m - col0 - 0.5
    v = points[:, 1] / cell_m - row0 - 0.5
    return np.round(np.stack([u, v], axis=1) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def draw_mask(polylines: list[FloatArray], cell_m: float, *, filled: bool,
              holes: list[FloatArray] | None = None) -> CropMask:
    """OR of the polylines drawn 1 px wide (`filled=False`) or as filled polygons (`filled=True`,
    then `holes` are cleared), all in global metres."""
    if not polylines:
        raise ValueError("draw_mask needs at least one polyline")
    polylines = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines]
    row0, col0, height, width = _window(polylines, cell_m)
    canvas = np.zeros((height, width), dtype=np.uint8)
    for line in polylines:
        pixels = _to_pixels(line, row0, col0, cell_m)
        if filled:
            cv2.fillPoly(canvas, [pixels], 1, lineType=cv2.LINE_8, shift=_SHIFT)
        else:
            cv2.polylines(canvas, [pixels], False, 1, thickness=1, lineType=cv2.LINE_8, shift=_SHIFT)
    for hole in holes or []:
        cv2.fillPoly(canvas, [_to_pixels(np.asarray(hole, dtype=np.float64), row0, col0, cell_m)], 0,
                     lineType=cv2.LINE_8, shift=_SHIFT)
    return CropMask(row0, col0, canvas, cell_m)


def mask_iou(a: CropMask, b: CropMask) -> float:
    """Intersection over union of two masks on the same grid."""
    r0, c0 = max(a.row0, b.row0), max(a.col0, b.col0)
    r1 = min(a.row0 + a.mask.shape[0], b.row0 + b.mask.shape[0])
    c1 = min(a.col0 + a.mask.shape[1], b.col0 + b.mask.shape[1])
    inter = 0
    if r1 > r0 and c1 > c0:
        wa = a.mask[r0 - a.row0:r1 - a.row0, c0 - a.col0:c1 - a.col0]
        wb = b.mask[r0 - b.row0:r1 - b.row0, c0 - b.col0:c1 - b.col0]
        inter = int(np.count_nonzero(wa & wb))
    union = a.area_px + b.area_px - inter
    return inter / union if union > 0 else 0.0


@numba.njit(cache=True)
def _fps_kernel(points, k):  # noqa: ANN001, ANN202
    n = points.shape[0]
    chosen = np.empty(k, dtype=np.int64)
    nearest_sq = np.full(n, np.inf)
    last = 0
    chosen[0] = 0
    for s in range(1, k):
        lx = points[last, 0]
        ly = points[last, 1]
        far = -1.0
        far_i = 0
        for i in range(n):
            dx = points[i, 0] - lx
            dy = points[i, 1] - ly
            d = dx * dx + dy * dy
            if d < nearest_sq[i]:
                nearest_sq[i] = d
            if nearest_sq[i] > far:  # strict: the first of equally far points wins
                far = nearest_sq[i]
                far_i = i
        chosen[s] = far_i
        last = far_i
    return chosen


def farthest_point_sampling(points: FloatArray, k: int) -> FloatArray:
    """`k` points by farthest point sampling, starting from the first point; all of them (in order)
    when there are at most `k`."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    if len(points) <= k:
        return points.copy()
    return points[_fps_kernel(points, k)]
