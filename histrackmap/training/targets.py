"""Training targets of one frame, built from its `gt_instances` rows.

- vector targets: each GT polyline resampled to N_p points evenly by arc length (docs/data.md's
  training / matching GT), ROI-normalised; a polyline whose first and last points coincide is closed
  (its cyclic shifts are equivalent orders, `matcher.equivalent_orders`);
- GT track ids (`gt_track_id`, -1 where null) tell which instance a track query follows;
- BEV segmentation target: per class, the polylines drawn on the BEV grid at twice the BEV
  resolution (MapTracker's canvas), about 0.9 m wide.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from histrackmap.geometry.polyline import resample_polylines
from histrackmap.geometry.raster import BevGrid, rasterize_union
from histrackmap.model.bev_encoder import BevSegHead
from histrackmap.model.config import ModelConfig
from histrackmap.model.geometry import normalize_points
from histrackmap.training.matcher import is_closed
from histrackmap.types import NUM_CLASSES

SEG_LINE_WIDTH_M = 0.9


@dataclass(frozen=True)
class FrameTargets:
    class_ids: Tensor  # (G,) long
    points: Tensor  # (G, N_p, 2) ROI-normalised
    closed: Tensor  # (G,) bool
    track_ids: NDArray[np.int64]  # (G,) GT track id, -1 when unknown
    seg: Tensor  # (3, 2H, 2W) float 0 / 1

    def __len__(self) -> int:
        return int(self.class_ids.shape[0])

    def to(self, device: torch.device | str | None) -> "FrameTargets":
        """The same targets with their tensors on `device` (the network's)."""
        if device is None:
            return self
        return FrameTargets(class_ids=self.class_ids.to(device), points=self.points.to(device),
                            closed=self.closed.to(device), track_ids=self.track_ids, seg=self.seg.to(device))


def seg_grid(config: ModelConfig) -> BevGrid:
    return BevGrid(config.roi, config.bev_cell_m / BevSegHead.UPSAMPLE)


def build_targets(config: ModelConfig, polylines: list[NDArray[np.float64]], class_ids: NDArray[np.integer],
                  track_ids: NDArray[np.int64] | None = None) -> FrameTargets:
    """Targets of one frame from its GT polylines (local metres), classes and GT track ids."""
    count = len(polylines)
    class_array = np.asarray(class_ids, dtype=np.int64).reshape(count)
    ids = np.full(count, -1, dtype=np.int64) if track_ids is None else np.asarray(track_ids, dtype=np.int64)
    if count:
        resampled = resample_polylines([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines],
                                       config.num_points)
    else:
        resampled = np.zeros((0, config.num_points, 2))
    metres = torch.as_tensor(resampled, dtype=torch.float32)
    points = normalize_points(metres, config.roi)
    grid = seg_grid(config)
    thickness = max(1, int(round(SEG_LINE_WIDTH_M / grid.cell_m)))
    seg = np.zeros((NUM_CLASSES, grid.height, grid.width), dtype=np.float32)
    for class_id in range(NUM_CLASSES):
        members = [resampled[k] for k in np.flatnonzero(class_array == class_id)]
        if members:
            seg[class_id] = rasterize_union(grid, members, thickness_px=thickness)
    return FrameTargets(class_ids=torch.as_tensor(class_array), points=points, closed=is_closed(points),
                        track_ids=ids, seg=torch.as_tensor(seg))
