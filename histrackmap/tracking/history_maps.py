"""The history maps of one scene's tracks, stored as one float32 array, and their rigid warp.

All maps live in one C-contiguous `(H, W, capacity)` float32 array (cell-major, slot-minor): that is
the layout `cv2.warpAffine` warps as channels in one call, and `.reshape(H * W, capacity)` is the
flattened view the overlap products and sparse updates index without a copy. Each live track owns a
slot (a channel); an ended track's slot is zeroed and reused, so starting and ending tracks never
copies the array (it grows by doubling, and is compacted when mostly empty). `gather(slots)`
returns `(N, H, W)` maps in track order.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from histrackmap.geometry.raster import BevGrid

_CV_MAX_CHANNELS = 512  # cv2's CV_CN_MAX: warp at most this many maps per call
_MIN_CAPACITY = 32


def warp_maps(grid: BevGrid, maps_hwn: NDArray[np.float32], local_t_SE3_local_prev: NDArray[np.float64]) -> NDArray[np.float32]:
    """Warp `(H, W, N)` maps drawn in the previous local frame into the current one (bilinear).

    Cells that come from outside the previous grid become 0. Returns a new C-contiguous array.
    """
    height, width, count = maps_hwn.shape
    if count == 0:
        return np.zeros_like(maps_hwn)
    matrix = grid.pixel_warp_matrix(local_t_SE3_local_prev)
    parts = [cv2.warpAffine(np.ascontiguousarray(maps_hwn[:, :, start:start + _CV_MAX_CHANNELS]), matrix,
                            (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0).reshape(height, width, -1)
             for start in range(0, count, _CV_MAX_CHANNELS)]
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=2)


class HistoryMaps:
    """Slots of history maps `M_i` in the current local frame; the tracker maps tracks to slots."""

    def __init__(self, grid: BevGrid) -> None:
        self.grid = grid
        self._maps = np.zeros((grid.height, grid.width, 0), dtype=np.float32)
        self._free: list[int] = []
        self._live = 0

    def __len__(self) -> int:
        """Number of slots in use."""
        return self._live

    @property
    def capacity(self) -> int:
        return self._maps.shape[2]

    @property
    def flat(self) -> NDArray[np.float32]:
        """`(H * W, capacity)` view of every slot (free slots are all zero)."""
        return self._maps.reshape(self.grid.num_cells, self.capacity)

    def gather(self, slots: NDArray[np.int64]) -> NDArray[np.float32]:
        """`(N, H, W)` copy of the maps in `slots`, in that order."""
        return np.ascontiguousarray(np.moveaxis(self._maps[:, :, np.asarray(slots, dtype=np.int64)], 2, 0))

    def above(self, threshold: float) -> NDArray[np.bool_]:
        """`(H * W, capacity)` boolean: cells above `threshold` (never true in a free slot)."""
        return self.flat > threshold

    # ---- slot management ---------------------------------------------------------------------
    def allocate(self, count: int) -> NDArray[np.int64]:
        """`count` zeroed slots for new tracks."""
        if count > len(self._free):
            self._grow(self._live + count)
        slots = np.array(sorted(self._free)[:count], dtype=np.int64)
        taken = set(slots.tolist())
        self._free = [s for s in self._free if s not in taken]
        self._live += count
        return slots

    def release(self, slots: NDArray[np.int64]) -> None:
        """Free (and zero) the slots of ended tracks."""
        if len(slots) == 0:
            return
        self._maps[:, :, slots] = 0.0
        self._free.extend(int(s) for s in slots)
        self._live -= len(slots)

    def compact(self, slots: NDArray[np.int64]) -> NDArray[np.int64] | None:
        """When most slots are free, pack the live `slots` (in that order) into a smaller array.

        Returns the new slot of each entry of `slots`, or None when nothing changed.
        """
        if self.capacity <= 2 * _MIN_CAPACITY or 4 * self._live > self.capacity:
            return None
        capacity = max(_MIN_CAPACITY, 2 * self._live)
        packed = np.zeros((self.grid.height, self.grid.width, capacity), dtype=np.float32)
        packed[:, :, :len(slots)] = self._maps[:, :, slots]
        self._maps = packed
        self._free = list(range(len(slots), capacity))
        return np.arange(len(slots), dtype=np.int64)

    def _grow(self, needed: int) -> None:
        capacity = max(_MIN_CAPACITY, self.capacity)
        while capacity < needed:
            capacity *= 2
        extra = capacity - self.capacity
        self._free.extend(range(self.capacity, capacity))
        self._maps = np.concatenate(
            [self._maps, np.zeros((self.grid.height, self.grid.width, extra), dtype=np.float32)], axis=2)

    # ---- per-frame operations ------------------------------------------------------------------
    def warp(self, local_t_SE3_local_prev: NDArray[np.float64]) -> None:
        if self._live:
            self._maps = warp_maps(self.grid, self._maps, local_t_SE3_local_prev)

    def decay(self, decay_lambda: float) -> None:
        if decay_lambda != 1.0 and self._live:
            self._maps *= np.float32(decay_lambda)

    def max_update(self, cells: NDArray[np.int64], slots: NDArray[np.int64], values: NDArray[np.float32]) -> None:
        """`M[cell, slot] = max(M[cell, slot], value)` for each entry; (cell, slot) pairs must be unique."""
        if len(cells) == 0:
            return
        flat = self.flat
        flat[cells, slots] = np.maximum(flat[cells, slots], values)
