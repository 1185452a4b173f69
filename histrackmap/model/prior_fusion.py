"""Map-Trajectory Prior Fusion (paper Sec. 3.3): history maps initialise the track queries.

For T track queries with warped history maps `M_w` (T, H, W):

1. class embedding: `Q_track += CE_init[class of the track]` (`CE_init` in R^{3 x C});
2. valid pixels `M_val = M_w > tau_map` (computed by the caller, `history.valid_pixels`); at most
   `fusion_max_samples` per track are kept, evenly spaced in raster order;
3. PV prior: the valid cells are lifted to the ground (z = 0 in the local frame), projected with each
   camera's `image_SE3_local`, and `F_pv + PE_pv` is sampled (first FPN level) where visible, with
   `PE_pv = PE_cam + PE_coords` (an MLP of the camera's ego->image matrix plus a learned embedding of
   the feature map's coordinates); `Q_track = CA(Q_track, F_sampled_pv)`;
4. BEV prior: `F_bev + PE_bev` (sinusoidal) is gathered at the valid cells;
   `Q_track = CA(Q_track, F_sampled_bev)`.

The variable-length samples are padded per track with a key-padding mask. Every cross-attention
also sees one learned "no prior" key, so a track without valid pixels (or not visible in any
camera) attends to it instead of to nothing. Each CA is residual with a LayerNorm.
`use_class_embedding` / `use_pv_prior` / `use_bev_prior` switch the parts (stage 2: all; stage 3:
BEV prior only).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from histrackmap.model.backbone import feature_shapes
from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import MLP
from histrackmap.model.geometry import bev_cell_centres, bev_position_embedding, camera_descriptors, project_points


def select_evenly(mask: Tensor, limit: int) -> tuple[Tensor, Tensor]:
    """Per row of a (T, L) boolean mask, up to `limit` True positions, evenly spaced.

    Returns `(index (T, K), keep (T, K))` with K = min(limit, L): the column of each kept entry and
    whether the slot holds one (rows with fewer True entries are padded, keep False).
    """
    rows, length = mask.shape
    k = min(limit, length)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)  # True columns first, in order
    counts = mask.sum(dim=1)
    slots = torch.arange(k, device=mask.device)
    spread = torch.div(slots[None, :] * counts[:, None], k, rounding_mode="floor")
    position = torch.where(counts[:, None] > k, spread, slots[None, :].expand(rows, k)).clamp(max=length - 1)
    index = order.gather(1, position)
    keep = slots[None, :] < counts.clamp(max=k)[:, None]
    return index, keep


class PriorCrossAttention(nn.Module):
    """`Q = Norm(Q + CA(Q, keys))` with a key-padding mask and one learned always-present key."""

    def __init__(self, channels: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.attention = nn.MultiheadAttention(channels, heads, dropout=dropout, batch_first=True)
        self.no_prior = nn.Parameter(torch.zeros(1, 1, channels))
        self.norm = nn.LayerNorm(channels)

    def forward(self, query: Tensor, keys: Tensor, keep: Tensor) -> Tensor:
        """`query` (T, C), `keys` (T, K, C), `keep` (T, K) -> (T, C)."""
        count = query.shape[0]
        keys = torch.cat([self.no_prior.expand(count, 1, -1), keys], dim=1)
        padding = torch.cat([keep.new_zeros(count, 1), ~keep], dim=1)  # True = ignore
        attended = self.attention(query[:, None], keys, keys, key_padding_mask=padding, need_weights=False)[0]
        return self.norm(query + attended[:, 0])


class PriorFusion(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        channels = config.decoder_channels
        self.class_embedding = nn.Embedding(config.num_classes, channels)
        nn.init.normal_(self.class_embedding.weight, std=0.02)
        height, width = feature_shapes(config)[0]
        self.pv_coords = nn.Parameter(torch.randn(config.fpn_channels, height, width) * 0.02)
        self.pv_camera = MLP(12, config.fpn_channels, config.fpn_channels)
        self.pv_proj = nn.Linear(config.fpn_channels, channels)
        self.pv_attention = PriorCrossAttention(channels, config.fusion_heads, config.dropout)
        self.bev_proj = nn.Linear(config.bev_channels, channels)
        self.bev_attention = PriorCrossAttention(channels, config.fusion_heads, config.dropout)
        self.register_buffer("bev_pe", bev_position_embedding(config.grid, config.bev_channels), persistent=False)
        self.register_buffer("cell_xy", bev_cell_centres(config.grid).reshape(-1, 2), persistent=False)

    def forward(self, track_queries: Tensor, track_classes: Tensor, valid: Tensor, bev: Tensor, pv_level: Tensor,
                image_SE3_local: Tensor, image_hw: tuple[int, int]) -> Tensor:
        """`track_queries` (T, C), `track_classes` (T,) long, `valid` (T, H, W) bool, `bev` (C_bev, H, W),
        `pv_level` (N_cam, C_pv, h, w) (first FPN level), `image_SE3_local` (N_cam, 4, 4) -> (T, C)."""
        config = self.config
        query = track_queries
        if query.shape[0] == 0:
            return query
        if config.use_class_embedding:
            query = query + self.class_embedding(track_classes)
        if not (config.use_pv_prior or config.use_bev_prior):
            return query
        cells, keep = select_evenly(valid.flatten(1), config.fusion_max_samples)  # (T, K)
        if config.use_pv_prior:
            keys, pv_keep = self._pv_samples(cells, keep, pv_level, image_SE3_local, image_hw)
            query = self.pv_attention(query, keys, pv_keep)
        if config.use_bev_prior:
            features = (bev + self.bev_pe).flatten(1)  # (C_bev, HW)
            keys = self.bev_proj(features[:, cells].permute(1, 2, 0))  # (T, K, C)
            query = self.bev_attention(query, keys, keep)
        return query

    def _pv_samples(self, cells: Tensor, keep: Tensor, pv_level: Tensor, image_SE3_local: Tensor,
                    image_hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """Keys `(T, K', C)` and mask `(T, K')` of the valid cells seen by the cameras."""
        count, k = cells.shape
        num_cams = pv_level.shape[0]
        ground = F.pad(self.cell_xy[cells], (0, 1))  # (T, K, 3), z = 0
        sample, visible = project_points(ground, image_SE3_local, image_hw)  # (N_cam, T, K, 2), (N_cam, T, K)
        visible = visible & keep[None]
        camera = self.pv_camera(camera_descriptors(image_SE3_local, self.config.roi, image_hw))  # (N_cam, C_pv)
        features = pv_level + self.pv_coords[None] + camera[:, :, None, None]
        sampled = F.grid_sample(features, sample, mode="bilinear", padding_mode="zeros", align_corners=False)
        # (N_cam, C_pv, T, K) -> (T, N_cam * K, C_pv), then keep at most K visible samples per track
        sampled = sampled.permute(2, 0, 3, 1).reshape(count, num_cams * k, -1)
        visible = visible.permute(1, 0, 2).reshape(count, num_cams * k)
        index, pv_keep = select_evenly(visible, self.config.fusion_max_samples)
        chosen = sampled.gather(1, index[..., None].expand(-1, -1, sampled.shape[-1]))
        return self.pv_proj(chosen), pv_keep
