"""Detection queries seeded from a dense BEV head (issue 25: a decoder that learns in hundreds of steps).

Deformable DETR's two-stage variant and DINO's mixed query selection start the decoder's queries
where a dense head on the encoder output finds objects instead of at learned, input-independent
places; for maps MGMap and Mask2Map seed them from a BEV line mask. Here (`ModelConfig.seed_queries`):

1. `DenseHead`: per-class line logits `(3, H, W)` on `F_bev` (3x3 conv, ReLU, 1x1 conv), trained by
   an auxiliary loss against the GT raster pooled to the BEV grid (`losses.dense_loss`);
2. `greedy_peaks`: per class, up to `k` cells picked greedily by probability, each suppressing the
   cells of its class within `radius` cells (Chebyshev) of it, so that the seeds spread along a line
   instead of piling on its strongest cells (a thin line's probabilities are a plateau, which
   CenterNet's 3x3 max-pool NMS keeps whole);
3. `principal_directions`: each seed's line direction from the structure tensor of its class's
   probabilities in a `(2 radius + 1)`-cell window (the principal axis of the weighted cells);
4. `seed_segments`: a straight segment of `length_m` through each seed along its direction, the
   seeded query's initial reference points; its content is its learned slot embedding plus the
   projected `F_bev` at the seed and a class embedding.

The seeds are chosen without gradient (the proposals of two-stage DETR are detached too); the dense
head learns from its own loss only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from histrackmap.types import Roi

DENSE_PRIOR = 0.01  # the dense head's initial probability (focal-loss prior, as the class heads')


@dataclass(frozen=True)
class Seeds:
    """Seed cells of one frame: `class_ids` (K,) long, `cells` (K, 2) long (row, column) of the BEV grid,
    `scores` (K,) the dense head's probability there."""

    class_ids: Tensor
    cells: Tensor
    scores: Tensor

    def __len__(self) -> int:
        return int(self.class_ids.shape[0])


class DenseHead(nn.Module):
    """`F_bev` (C_bev, H, W) -> per-class line logits (3, H, W)."""

    def __init__(self, bev_channels: int, hidden: int, num_classes: int) -> None:
        super().__init__()
        self.hidden = nn.Conv2d(bev_channels, hidden, 3, padding=1)
        self.out = nn.Conv2d(hidden, num_classes, 1, bias=False)
        self.bias = nn.Parameter(torch.full((num_classes, 1, 1), float(torch.logit(torch.tensor(DENSE_PRIOR)))))

    def forward(self, bev: Tensor) -> Tensor:
        return self.out(F.relu(self.hidden(bev[None])))[0] + self.bias


@torch.no_grad()
def greedy_peaks(probability: Tensor, k: int, radius: int) -> Seeds:
    """Per class of `probability` (C, H, W), `k` cells by greedy suppression: take the most probable
    cell left (ties: the first in raster order), remove every cell within `radius` cells of it
    (max(|drow|, |dcol|) <= radius), repeat. A class with fewer than `k` cells left after suppression
    takes its remaining best suppressed cells (every class gets exactly `k` seeds, `k <= H W`)."""
    classes, height, width = probability.shape
    if not 1 <= k <= height * width or radius < 0:
        raise ValueError(f"greedy_peaks: need 1 <= k <= {height * width} and radius >= 0, got {k} / {radius}")
    flat = probability.reshape(classes, height * width).float()
    rows = torch.arange(height * width, device=flat.device) // width
    cols = torch.arange(height * width, device=flat.device) % width
    live = flat.clone()
    picked = torch.empty(classes, k, dtype=torch.long, device=flat.device)
    taken = torch.zeros_like(flat, dtype=torch.bool)
    for slot in range(k):
        # a suppressed cell ranks below every live one but above a taken one: -1 - (1 - p) keeps its order
        ranked = torch.where(taken, torch.full_like(flat, -3.0), torch.where(live >= 0, live, flat - 2.0))
        index = ranked.argmax(dim=1)  # the first maximum: ties go to the lower raster index
        picked[:, slot] = index
        taken[torch.arange(classes, device=flat.device), index] = True
        near = ((rows[None] - rows[index][:, None]).abs() <= radius) & ((cols[None] - cols[index][:, None]).abs() <= radius)
        live = torch.where(near, torch.full_like(live, -1.0), live)
    class_ids = torch.arange(classes, device=flat.device).repeat_interleave(k)
    index = picked.reshape(-1)
    cells = torch.stack([rows[index], cols[index]], dim=-1)
    return Seeds(class_ids=class_ids, cells=cells, scores=flat[class_ids, index])


@torch.no_grad()
def principal_directions(probability: Tensor, seeds: Seeds, radius: int) -> Tensor:
    """(K, 2) unit (dx, dy) in grid axes (columns, rows): the principal axis of the probabilities of
    each seed's class in the `(2 radius + 1)^2` window around it (the eigenvector of the weighted
    second moments' largest eigenvalue; `(1, 0)` where the window holds no probability)."""
    count = len(seeds)
    if count == 0:
        return probability.new_zeros(0, 2)
    padded = F.pad(probability.float(), (radius, radius, radius, radius))
    offsets = torch.arange(-radius, radius + 1, device=probability.device, dtype=torch.float32)
    dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")
    rows = seeds.cells[:, 0][:, None, None] + radius + dy.long()[None]
    cols = seeds.cells[:, 1][:, None, None] + radius + dx.long()[None]
    weight = padded[seeds.class_ids[:, None, None], rows, cols]  # (K, w, w)
    total = weight.sum(dim=(1, 2)).clamp(min=1e-12)
    mean_x = (weight * dx).sum(dim=(1, 2)) / total
    mean_y = (weight * dy).sum(dim=(1, 2)) / total
    sxx = (weight * dx * dx).sum(dim=(1, 2)) / total - mean_x ** 2
    syy = (weight * dy * dy).sum(dim=(1, 2)) / total - mean_y ** 2
    sxy = (weight * dx * dy).sum(dim=(1, 2)) / total - mean_x * mean_y
    angle = 0.5 * torch.atan2(2.0 * sxy, sxx - syy)
    return torch.stack([angle.cos(), angle.sin()], dim=-1)


def seed_segments(seeds: Seeds, directions: Tensor, num_points: int, length_m: float, cell_m: float,
                  roi: Roi) -> Tensor:
    """(K, N_p, 2) ROI-normalised straight segments of `length_m` centred on each seed's cell centre
    along its direction (grid axes: columns along x, rows along y), clamped to [0.02, 0.98]."""
    centre_x = (seeds.cells[:, 1].float() + 0.5) * cell_m - roi.half_x_m
    centre_y = (seeds.cells[:, 0].float() + 0.5) * cell_m - roi.half_y_m
    steps = torch.linspace(-0.5, 0.5, num_points, device=directions.device)[None, :, None] * length_m
    metres = torch.stack([centre_x, centre_y], dim=-1)[:, None, :] + steps * directions[:, None, :]
    extent = metres.new_tensor([roi.x_extent_m, roi.y_extent_m])
    half = metres.new_tensor([roi.half_x_m, roi.half_y_m])
    return ((metres + half) / extent).clamp(0.02, 0.98)


class QuerySeeder(nn.Module):
    """The dense head and what turns its seeds into detection queries (content, reference points)."""

    def __init__(self, bev_channels: int, channels: int, num_classes: int, per_class: int, radius: int,
                 length_m: float) -> None:
        super().__init__()
        self.per_class, self.radius, self.length_m = per_class, radius, length_m
        self.head = DenseHead(bev_channels, max(bev_channels, 16), num_classes)
        self.feature_proj = nn.Linear(bev_channels, channels)
        self.class_embedding = nn.Embedding(num_classes, channels)
        nn.init.normal_(self.class_embedding.weight, std=0.02)

    @property
    def count(self) -> int:
        return self.per_class * self.class_embedding.num_embeddings

    def forward(self, bev: Tensor, num_points: int, cell_m: float, roi: Roi) -> tuple[Tensor, Tensor, Tensor]:
        """`(dense logits (3, H, W), content (K, C), references (K, N_p, 2))` for `bev` (C_bev, H, W)."""
        logits = self.head(bev)
        probability = logits.detach().sigmoid()
        seeds = greedy_peaks(probability, self.per_class, self.radius)
        directions = principal_directions(probability, seeds, self.radius)
        references = seed_segments(seeds, directions, num_points, self.length_m, cell_m, roi)
        features = bev[:, seeds.cells[:, 0], seeds.cells[:, 1]].T  # (K, C_bev)
        content = self.feature_proj(features) + self.class_embedding(seeds.class_ids)
        return logits, content, references


__all__ = ["DENSE_PRIOR", "DenseHead", "QuerySeeder", "Seeds", "greedy_peaks", "principal_directions",
           "seed_segments"]
