"""PV -> BEV: BEVFormer-style spatial cross-attention in plain PyTorch, with MapTracker's BEV memory.

Every BEV cell is a query. Its pillar (the cell centre at `pillar_heights_m`) is projected into each
camera with the frame's `image_SE3_local` matrices; around each projected point the query samples the
FPN levels with learned offsets and attention weights (deformable attention, `F.grid_sample`, no
compiled ops). `bev_points_per_level` points per head and level are spread over the pillar heights
(point p starts from height p mod Z, BEVFormer's grouping). A camera in which no height of the pillar
is visible contributes nothing; the contributions of the others are averaged.

BEV memory: the previous frame's `F_bev`, warped into this frame by the ego motion, is fused with
the BEV queries before the first layer (concatenation with its validity mask and a small conv net,
taking the place of BEVFormer's temporal self-attention). The first frame fuses a zero memory.

`BevSegHead`: the BEV segmentation head of training stage 1 (3 class masks at twice the BEV
resolution, MapTracker's canvas).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from histrackmap.model.config import ModelConfig
from histrackmap.model.geometry import bev_cell_centres, project_points


@dataclass(frozen=True)
class CameraSlots:
    """Which BEV queries each camera sees, computed once per frame for every encoder layer: per camera
    the queries whose pillar it sees first (in query order), then padding to the camera that sees most."""

    order: Tensor  # (N_cam, L) query index of each slot
    used: Tensor  # (N_cam, L) bool: the slot holds a seen query (else padding)
    samples: Tensor  # (N_cam, L, Z, 2) grid_sample coordinates of the slot's pillar heights
    cameras_per_query: Tensor  # (Q,) cameras that see each query, at least 1

    @classmethod
    def of(cls, pillar_samples: Tensor, pillar_visible: Tensor) -> "CameraSlots":
        """From `pillar_samples` (N_cam, Q, Z, 2) and `pillar_visible` (N_cam, Q, Z)."""
        hit = pillar_visible.any(-1)  # (N_cam, Q)
        counts = hit.sum(1)
        slots = max(1, int(counts.max()))
        order = torch.argsort((~hit).to(torch.int8), dim=1, stable=True)[:, :slots]
        used = torch.arange(slots, device=hit.device)[None, :] < counts[:, None]
        heights = pillar_samples.shape[2]
        samples = pillar_samples.gather(1, order[:, :, None, None].expand(-1, -1, heights, 2))
        return cls(order=order, used=used, samples=samples, cameras_per_query=hit.sum(0).clamp(min=1))


class SpatialCrossAttention(nn.Module):
    """Deformable attention of BEV queries to multi-camera, multi-level PV features."""

    def __init__(self, channels: int, value_channels: int, heads: int, levels: int, points: int, heights: int) -> None:
        super().__init__()
        self.heads, self.levels, self.points, self.heights = heads, levels, points, heights
        self.sampling_offsets = nn.Linear(channels, heads * levels * points * 2)
        self.attention_weights = nn.Linear(channels, heads * levels * points)
        self.value_proj = nn.Conv2d(value_channels, channels, 1)
        self.output_proj = nn.Linear(channels, channels)
        self.register_buffer("height_of_point", torch.arange(points) % heights, persistent=False)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # Deformable DETR's start: offsets fanned out on a circle per head, uniform attention.
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.heads, dtype=torch.float32) * (2.0 * torch.pi / self.heads)
        directions = torch.stack([angles.cos(), angles.sin()], dim=-1)
        directions = directions / directions.abs().max(dim=-1, keepdim=True).values
        bias = directions[:, None, None, :].repeat(1, self.levels, self.points, 1)
        ring = torch.arange(self.points, dtype=torch.float32) // self.heights + 1.0  # 1, 1, .., 2, 2, .. px
        bias = bias * ring[None, None, :, None]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def forward(self, query: Tensor, slots: CameraSlots, features: list[Tensor]) -> Tensor:
        """`query` (Q, C) with its position added; `slots`: which queries each camera sees and where
        (`CameraSlots.of`, the same for every layer); `features` per level (N_cam, C_pv, h, w). Returns (Q, C).

        Each camera samples only the queries whose pillar it sees (BEVFormer's rebatching: a BEV cell is
        in one or two of the cameras), padded to the camera that sees the most; a camera that does not
        see a pillar contributes nothing to it, and the contributions of the others are averaged."""
        num_queries, channels = query.shape
        num_cams, slot_count = slots.order.shape
        heads, levels, points = self.heads, self.levels, self.points
        head_channels = channels // heads
        order = slots.order.reshape(-1)
        # the heads only for the seen slots: gather the queries' rows once (2-D index_select), then put
        # every level's locations and weights in the (camera * head, level, point, slot) layout that
        # grid_sample returns its samples in, so the weighted sum runs along contiguous slots
        # offsets are in feature pixels, grid_sample's [-1, 1] spans the map: the linear layer's rows
        # scaled by 2 / size of their level and axis give grid_sample units at once
        steps = self._pixel_steps(features, query).expand(heads, levels, points, 2).reshape(-1)
        offsets = F.linear(query, self.sampling_offsets.weight * steps[:, None], self.sampling_offsets.bias * steps)
        offsets = offsets.index_select(0, order).view(num_cams, slot_count, heads, levels, points, 2)
        weights = self.attention_weights(query).view(num_queries, heads, levels * points).softmax(-1)
        weights = weights.reshape(num_queries, -1).index_select(0, order)
        weights = weights.view(num_cams, slot_count, heads, levels, points).permute(3, 0, 2, 4, 1)
        weights = weights.reshape(levels, num_cams * heads, 1, points, slot_count)
        start = slots.samples[:, :, self.height_of_point, :]  # (N_cam, L, P, 2)
        location = start[:, :, None, None] + offsets  # (N_cam, L, heads, levels, P, 2)
        location = location.permute(3, 0, 2, 4, 1, 5).reshape(levels, num_cams * heads, points, slot_count, 2)
        total = None
        for level, feature in enumerate(features):
            height, width = feature.shape[-2:]
            value = self.value_proj(feature).view(num_cams * heads, head_channels, height, width)
            sampled = F.grid_sample(value, location[level], mode="bilinear", padding_mode="zeros",
                                    align_corners=False)  # (N_cam * heads, C / heads, P, L)
            weighted = (sampled * weights[level]).sum(2)  # (N_cam * heads, C / heads, L)
            total = weighted if total is None else total + weighted
        total = total.view(num_cams, channels, slot_count) * slots.used[:, None, :].to(query.dtype)
        gathered = total.permute(1, 0, 2).reshape(channels, num_cams * slot_count)  # (C, N_cam * L)
        summed = query.new_zeros(channels, num_queries).index_add(1, order, gathered)
        averaged = summed / slots.cameras_per_query.to(query.dtype)  # (C, Q)
        return self.output_proj(averaged.T)

    @staticmethod
    def _pixel_steps(features: list[Tensor], query: Tensor) -> Tensor:
        """(levels, 2): one feature pixel of each level in grid_sample units (its [-1, 1] spans the map,
        2 / size per pixel), x then y; the sampling offsets are in feature pixels."""
        return query.new_tensor([[2.0 / feature.shape[-1], 2.0 / feature.shape[-2]] for feature in features])[:, None]


class BevEncoderLayer(nn.Module):
    """Spatial cross-attention, norm, FFN, norm (BEVFormer's order without the temporal self-attention)."""

    def __init__(self, config: ModelConfig, levels: int) -> None:
        super().__init__()
        channels = config.bev_channels
        self.cross_attention = SpatialCrossAttention(channels, config.fpn_channels, config.bev_heads, levels,
                                                     config.bev_points_per_level, len(config.pillar_heights_m))
        self.norm1 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, config.bev_ffn_channels), nn.ReLU(inplace=True),
                                 nn.Dropout(config.dropout), nn.Linear(config.bev_ffn_channels, channels))
        self.norm2 = nn.LayerNorm(channels)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, query: Tensor, position: Tensor, slots: CameraSlots, features: list[Tensor]) -> Tensor:
        attended = self.cross_attention(query + position, slots, features)
        query = self.norm1(query + self.dropout(attended))
        return self.norm2(query + self.dropout(self.ffn(query)))


class BevMemoryFusion(nn.Module):
    """Fuse the warped previous BEV features (and where they are valid) into the BEV queries."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(2 * channels + 1, channels, 3, 1, 1, bias=False), nn.GroupNorm(min(groups, channels), channels),
            nn.ReLU(inplace=True), nn.Conv2d(channels, channels, 3, 1, 1))

    def forward(self, query_bev: Tensor, memory: Tensor, memory_valid: Tensor) -> Tensor:
        """All (C, H, W) except `memory_valid` (1, H, W); returns (C, H, W)."""
        fused = self.net(torch.cat([query_bev, memory * memory_valid, memory_valid], dim=0)[None])[0]
        return query_bev + fused


class BevEncoder(nn.Module):
    """`F_pv` (3 levels) + camera matrices (+ warped BEV memory) -> `F_bev` (C_bev, H, W)."""

    def __init__(self, config: ModelConfig, levels: int = 3) -> None:
        super().__init__()
        self.config = config
        height, width = config.bev_shape
        channels = config.bev_channels
        self.query = nn.Parameter(torch.randn(channels, height, width) * 0.02)
        self.row_embedding = nn.Parameter(torch.randn(channels // 2, height, 1) * 0.02)
        self.col_embedding = nn.Parameter(torch.randn(channels - channels // 2, 1, width) * 0.02)
        self.memory = BevMemoryFusion(channels, config.norm_groups) if config.use_bev_memory else None
        self.layers = nn.ModuleList(BevEncoderLayer(config, levels) for _ in range(config.bev_layers))
        centres = bev_cell_centres(config.grid)  # (H, W, 2)
        heights = torch.tensor(config.pillar_heights_m, dtype=torch.float32)
        pillars = torch.cat([centres[:, :, None, :].expand(height, width, len(heights), 2),
                             heights[None, None, :, None].expand(height, width, len(heights), 1)], dim=-1)
        self.register_buffer("pillars", pillars.reshape(height * width, len(heights), 3), persistent=False)

    def camera_slots(self, image_SE3_local: Tensor, image_hw: tuple[int, int]) -> CameraSlots:
        """Where each pillar falls in each camera (`project_points`, `CameraSlots.of`).

        Without autograd (inference) the last rig's slots are kept and reused while the camera matrices
        are the same bytes: a scene's cameras keep their matrices from frame to frame, and the
        projection and sort are ~3% of a tiny network's frame on a CPU."""
        if torch.is_grad_enabled():
            return CameraSlots.of(*project_points(self.pillars, image_SE3_local, image_hw))
        key = (image_SE3_local.detach().cpu().numpy().tobytes(), str(image_SE3_local.dtype), tuple(image_hw),
               str(image_SE3_local.device),
               str(self.pillars.device), torch.is_inference_mode_enabled())
        cached = getattr(self, "_slots_cache", None)
        if cached is None or cached[0] != key:
            cached = (key, CameraSlots.of(*project_points(self.pillars, image_SE3_local, image_hw)))
            self._slots_cache = cached
        return cached[1]

    def position(self) -> Tensor:
        """(C, H, W) learned row + column position embedding of the BEV queries."""
        height, width = self.config.bev_shape
        return torch.cat([self.row_embedding.expand(-1, height, width), self.col_embedding.expand(-1, height, width)])

    def forward(self, pv_features: list[Tensor], image_SE3_local: Tensor, image_hw: tuple[int, int],
                memory: Tensor | None = None, memory_valid: Tensor | None = None) -> Tensor:
        channels = self.config.bev_channels
        height, width = self.config.bev_shape
        query = self.query
        if self.memory is not None:
            if memory is None:
                memory = query.new_zeros(channels, height, width)
                memory_valid = query.new_zeros(1, height, width)
            query = self.memory(query, memory, memory_valid)
        slots = self.camera_slots(image_SE3_local, image_hw)
        flat = query.flatten(1).T  # (HW, C)
        position = self.position().flatten(1).T
        for layer in self.layers:
            flat = layer(flat, position, slots, pv_features)
        return flat.T.reshape(channels, height, width)


class BevSegHead(nn.Module):
    """BEV semantic segmentation (training stage 1): (C, H, W) -> (3, 2H, 2W) logits."""

    UPSAMPLE = 2

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        channels = config.bev_channels
        self.net = nn.Sequential(nn.Conv2d(channels, channels, 3, 1, 1), nn.ReLU(inplace=True),
                                 nn.Conv2d(channels, config.num_classes, 1))
        nn.init.constant_(self.net[-1].bias, -4.6)  # start at p = 0.01 (focal loss prior)

    def forward(self, bev: Tensor) -> Tensor:
        upsampled = F.interpolate(bev[None], scale_factor=self.UPSAMPLE, mode="bilinear", align_corners=False)
        return self.net(upsampled)[0]
