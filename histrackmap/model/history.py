"""The network's instance-level history maps (docs/model.md step 5, paper Sec. 3.2), on the shared parts.

Rasterisation is `histrackmap.geometry.raster.rasterize_polylines_flat` (cv2, the tracker's), the
rigid warp is `histrackmap.tracking.history_maps.warp_maps`; this module only arranges them for the
network's track state, where maps are kept as one `(T, H, W)` float32 array in track order:

- `Raster(P)`: a polyline drawn on the BEV grid (a ped crossing's closed outline), values 0 / 1;
- newborn instance j: `M = Raster(P_j) * S_j`;
- tracked instance i matched to query j: `M_i^t = max(lambda * M_w^t, Raster(P_j^t) * S_j^t)` where
  `M_w^t = Warp(M_i^{t-1}, T^t)`;
- valid pixels for the prior fusion: `M_w^t > tau_map` (before the decay);
- a lost track's map is dropped with the track.
No gradients flow through the maps.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from histrackmap.geometry.raster import BevGrid, rasterize_polylines_flat
from histrackmap.tracking.history_maps import warp_maps
from histrackmap.types import MapClass

Maps = NDArray[np.float32]


def empty_maps(grid: BevGrid) -> Maps:
    return np.zeros((0, grid.height, grid.width), dtype=np.float32)


def rasterize_instances(grid: BevGrid, points_xy_m: NDArray[np.float64], class_ids: NDArray[np.integer], *,
                        thickness_px: int) -> Maps:
    """`Raster(P)`: (N, H, W) float32 0 / 1 of (N, N_p, 2) metric polylines (ped crossings closed)."""
    points_xy_m = np.asarray(points_xy_m, dtype=np.float64)
    count, num_points = points_xy_m.shape[:2] if points_xy_m.ndim == 3 else (0, 0)
    if count == 0:
        return empty_maps(grid)
    offsets = np.arange(count + 1, dtype=np.int64) * num_points
    closed = np.asarray(class_ids) == int(MapClass.PED_CROSSING)
    masks = rasterize_polylines_flat(grid, points_xy_m.reshape(-1, 2), offsets, thickness_px=thickness_px,
                                     closed=closed)
    return masks.astype(np.float32)


def warp_history(grid: BevGrid, maps: Maps, local_t_SE3_local_prev: NDArray[np.float64]) -> Maps:
    """`M_w = Warp(M, T)`: (T, H, W) maps of the previous frame, bilinearly moved into this one."""
    if len(maps) == 0:
        return maps
    warped = warp_maps(grid, np.ascontiguousarray(np.moveaxis(maps, 0, 2)), local_t_SE3_local_prev)
    return np.ascontiguousarray(np.moveaxis(warped, 2, 0))


def valid_pixels(warped_maps: Maps, tau_map: float) -> NDArray[np.bool_]:
    """`M_val = M_w > tau_map`."""
    return warped_maps > np.float32(tau_map)


def update_history(
    warped_maps: Maps,
    keep_track: NDArray[np.bool_],
    track_rasters: Maps,
    track_scores: NDArray[np.float32],
    newborn_rasters: Maps,
    newborn_scores: NDArray[np.float32],
    decay_lambda: float,
) -> Maps:
    """The history maps of the next track set: kept tracks first (in order), then newborns.

    Kept track i: `max(lambda * M_w_i, Raster_i * S_i)`; newborn j: `Raster_j * S_j`.
    """
    kept = np.asarray(keep_track, dtype=bool)
    tracked = np.maximum(np.float32(decay_lambda) * warped_maps[kept],
                         track_rasters[kept] * np.asarray(track_scores, dtype=np.float32)[kept, None, None])
    newborn = newborn_rasters * np.asarray(newborn_scores, dtype=np.float32)[:, None, None]
    return np.ascontiguousarray(np.concatenate([tracked, newborn], axis=0), dtype=np.float32)
