"""The history maps of one scene's tracks as one float32 array, and their rigid warp.

All maps live in one C-contiguous `(H, W, N)` float32 array (cell-major, track-minor): that is the
layout `cv2.warpAffine` warps as N channels in one call, and `valid.reshape(H * W, N)` is the
flattened mask the overlap products need without a copy. `as_nhw()` gives the `(N, H, W)` view.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from histrackmap.geometry.raster import BevGrid

_CV_MAX_CHANNELS = 512  # cv2's CV_CN_MAX: warp at most this many maps per call


def warp_maps(grid: BevGrid, maps_hwn: NDArray[np.float32], local_t_SE3_local_prev: NDArray[np.float64]) -> NDArray[np.float32]:
    """Warp `(H, W, N)` maps drawn in the previous local frame into the current one (bilinear).

    Cells that come from outside the previous grid become 0. Returns a new C-contiguous array.
    """
    height, width, count = maps_hwn.shape
    if count == 0:
        return np.zeros_like(maps_hwn)
    matrix = grid.pixel_warp_matrix(local_t_SE3_local_prev)
    if count <= _CV_MAX_CHANNELS:
        warped = cv2.warpAffine(maps_hwn, matrix, (width, height), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return warped.reshape(height, width, count)
    out = np.empty_like(maps_hwn)
    for start in range(0, count, _CV_MAX_CHANNELS):
        stop = min(start + _CV_MAX_CHANNELS, count)
        chunk = np.ascontiguousarray(maps_hwn[:, :, start:stop])
        warped = cv2.warpAffine(chunk, matrix, (width, height), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[:, :, start:stop] = warped.reshape(height, width, stop - start)
    return out


class HistoryMaps:
    """The maps `M_i` of the live tracks, in the current local frame, index-aligned with the tracks."""

    def __init__(self, grid: BevGrid) -> None:
        self.grid = grid
        self._maps = np.zeros((grid.height, grid.width, 0), dtype=np.float32)

    def __len__(self) -> int:
        return self._maps.shape[2]

    @property
    def hwn(self) -> NDArray[np.float32]:
        """The `(H, W, N)` array itself (do not resize it from outside)."""
        return self._maps

    def as_nhw(self) -> NDArray[np.float32]:
        """`(N, H, W)` view of the maps."""
        return np.moveaxis(self._maps, 2, 0)

    def warp(self, local_t_SE3_local_prev: NDArray[np.float64]) -> None:
        self._maps = warp_maps(self.grid, self._maps, local_t_SE3_local_prev)

    def valid_flat(self, tau_map: float) -> NDArray[np.bool_]:
        """`(H * W, N)` boolean: cells above `tau_map`."""
        return (self._maps > tau_map).reshape(self.grid.num_cells, len(self))

    def decay(self, decay_lambda: float) -> None:
        if decay_lambda != 1.0:
            self._maps *= np.float32(decay_lambda)

    def update(self, track_index: NDArray[np.int64], rasters_nhw: NDArray[np.uint8], scores: NDArray[np.float32]) -> None:
        """`M_k = max(M_k, raster * score)` for the given tracks (decay applied before)."""
        if len(track_index) == 0:
            return
        drawn = np.moveaxis(rasters_nhw, 0, 2).astype(np.float32) * scores.astype(np.float32)
        self._maps[:, :, track_index] = np.maximum(self._maps[:, :, track_index], drawn)

    def keep_and_append(self, keep_index: NDArray[np.int64], rasters_nhw: NDArray[np.uint8],
                        scores: NDArray[np.float32]) -> None:
        """Keep the maps at `keep_index` (in that order) and append `raster * score` for new tracks."""
        new = np.moveaxis(rasters_nhw, 0, 2).astype(np.float32) * scores.astype(np.float32)
        self._maps = np.ascontiguousarray(np.concatenate([self._maps[:, :, keep_index], new], axis=2))
