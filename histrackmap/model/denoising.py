"""Polyline denoising groups (issue 25: a decoder that learns in hundreds of steps).

DN-DETR (and for maps SQD-MapNet) feed noised copies of the GT as extra decoder queries during
training and ask each to reconstruct the instance it was made from: assigned without matching, so
the refinement learns from a stable target from the first step instead of waiting for the Hungarian
assignment to settle. Here (`ModelConfig.denoise_groups`, training only):

- `noised_queries`: `groups` copies of every GT polyline of the frame, each shifted as a whole by a
  uniform offset of up to `shift_m` per axis and each point jittered by Gaussian noise of `point_m`
  (metres), clamped inside the ROI; the query's content is the embedding of its class, replaced by a
  random other class with probability `label_flip` (DN-DETR's label noise);
- `group_mask`: the self-attention mask that isolates the groups: a query attends to its own group
  only (the matching queries, detection and track, are group 0 and never see a denoising query);
- its loss (`losses.denoise_loss`): each denoising query's points against the GT order it was made
  from, its class against the instance's class, over every decoder layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from histrackmap.types import Roi

@dataclass(frozen=True)
class DenoisingQueries:
    """The denoising queries of one frame: `references` (D, N_p, 2) ROI-normalised noised polylines,
    `class_ids` (D,) the class fed as content (label noise applied), `gt_index` (D,) the GT instance each
    reconstructs, `group` (D,) its group (1, 2, ...; 0 is the matching queries')."""

    references: Tensor
    class_ids: Tensor
    gt_index: Tensor
    group: Tensor

    def __len__(self) -> int:
        return int(self.gt_index.shape[0])


def noised_queries(points: Tensor, class_ids: Tensor, groups: int, shift_m: float, point_m: float,
                   label_flip: float, roi: Roi, rng: np.random.Generator, num_classes: int = 3) -> DenoisingQueries:
    """`groups` noised copies of the GT `points` (G, N_p, 2) ROI-normalised, `class_ids` (G,)."""
    count, num_points = points.shape[:2]
    total = count * groups
    scale = np.array([roi.x_extent_m, roi.y_extent_m])
    shift = rng.uniform(-shift_m, shift_m, size=(total, 1, 2)) / scale
    jitter = rng.normal(0.0, point_m, size=(total, num_points, 2)) / scale if point_m > 0 else 0.0
    noise = torch.as_tensor(shift + jitter, dtype=points.dtype, device=points.device)
    references = (points.repeat(groups, 1, 1) + noise).clamp(0.01, 0.99)
    labels = class_ids.repeat(groups).clone()
    flip = torch.as_tensor(rng.random(total) < label_flip, device=labels.device)
    other = torch.as_tensor(rng.integers(1, num_classes, size=total), device=labels.device)
    labels = torch.where(flip, (labels + other) % num_classes, labels)
    gt_index = torch.arange(count, device=points.device).repeat(groups)
    group = torch.arange(1, groups + 1, device=points.device).repeat_interleave(count)
    return DenoisingQueries(references=references, class_ids=labels, gt_index=gt_index, group=group)


def group_mask(groups: Tensor) -> Tensor:
    """(N, N) self-attention mask, True where query i must not attend to query j: the queries of
    different groups (`groups` (N,) long)."""
    return groups[:, None] != groups[None, :]


__all__ = ["DenoisingQueries", "group_mask", "noised_queries"]
