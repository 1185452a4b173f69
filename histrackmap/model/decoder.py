"""MapDecoder: detection queries plus propagated track queries -> points, class logits, scores.

Queries are `[N_q detection queries; T track queries]`, each with `N_p` reference points in
ROI-normalised coordinates (detection queries: learned from their embedding; track queries: the
previous frame's points moved by the ego motion). Each of the `decoder_layers` layers is
self-attention over all queries, deformable cross-attention to `F_bev` around each query's `N_p`
reference points (`decoder_points_per_ref` learned offsets per head and point, `grid_sample`), and an
FFN (post-norm, as MapTracker). After every layer the heads predict

- points `P` (N, N_p, 2) in [0, 1]: the reference points refined in inverse-sigmoid space (the
  refined points, detached, are the next layer's reference points), by an MLP on the query (the
  paper's head) or, with `decoder_point_window`, per point from the BEV patch it sees (`PointReadout`);
- class logits (N, 3) (ped_crossing, divider, boundary);
- the score `S = max_c sigmoid(logits)` (MapTracker's score).
Every layer's output is returned (auxiliary losses); the last one is the prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from histrackmap.model.config import ModelConfig
from histrackmap.model.denoising import DenoisingQueries, group_mask
from histrackmap.model.geometry import inverse_sigmoid
from histrackmap.model.seeding import QuerySeeder


@dataclass(frozen=True)
class DecoderOutput:
    """Per-layer predictions for all queries (detection queries first)."""

    points: Tensor  # (L, N, N_p, 2) ROI-normalised
    logits: Tensor  # (L, N, 3)
    queries: Tensor  # (N, C) last layer's query embeddings
    aux_points: Tensor | None = None  # (L, N_aux, N_p, 2) the one-to-many group (training only)
    aux_logits: Tensor | None = None  # (L, N_aux, 3)
    dense_logits: Tensor | None = None  # (3, H, W) the seeding dense head's line logits (`seeding`)
    dn_points: Tensor | None = None  # (L, D, N_p, 2) the denoising queries (`denoising`, training only)
    dn_logits: Tensor | None = None  # (L, D, 3)
    dn_gt_index: Tensor | None = None  # (D,) the GT instance each denoising query reconstructs

    @property
    def scores(self) -> Tensor:
        """(N,) last layer's score `S = max_c sigmoid(logits)`."""
        return self.logits[-1].sigmoid().max(dim=-1).values

    def float(self) -> "DecoderOutput":
        """float32 copies of whatever autocast (`--precision bf16`) made lower precision."""
        aux = self.aux_points is not None
        return DecoderOutput(points=self.points.float(), logits=self.logits.float(), queries=self.queries.float(),
                             aux_points=self.aux_points.float() if aux else None,
                             aux_logits=self.aux_logits.float() if aux else None,
                             dense_logits=None if self.dense_logits is None else self.dense_logits.float(),
                             dn_points=None if self.dn_points is None else self.dn_points.float(),
                             dn_logits=None if self.dn_logits is None else self.dn_logits.float(),
                             dn_gt_index=self.dn_gt_index)


class MLP(nn.Sequential):
    def __init__(self, in_channels: int, hidden: int, out_channels: int, layers: int = 2) -> None:
        modules: list[nn.Module] = []
        width = in_channels
        for _ in range(layers - 1):
            modules += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
            width = hidden
        modules.append(nn.Linear(width, out_channels))
        super().__init__(*modules)


class PointDeformableAttention(nn.Module):
    """Each query samples `F_bev` around each of its reference points (one BEV level)."""

    def __init__(self, channels: int, value_channels: int, heads: int, num_points: int, per_ref: int) -> None:
        super().__init__()
        self.heads, self.num_points, self.per_ref = heads, num_points, per_ref
        self.sampling_offsets = nn.Linear(channels, heads * num_points * per_ref * 2)
        self.attention_weights = nn.Linear(channels, heads * num_points * per_ref)
        self.value_proj = nn.Linear(value_channels, channels)
        self.output_proj = nn.Linear(channels, channels)
        # Deformable DETR's start: each head looks one way from every reference point (a ring of 1, 2, ..
        # BEV cells for the samples of a point), uniform attention; zero offsets would put every head on
        # the reference itself, blind to where the element really is.
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(heads, dtype=torch.float32) * (2.0 * torch.pi / heads)
        directions = torch.stack([angles.cos(), angles.sin()], dim=-1)
        directions = directions / directions.abs().max(dim=-1, keepdim=True).values
        ring = torch.arange(1, per_ref + 1, dtype=torch.float32)
        bias = directions[:, None, None, :] * ring[None, None, :, None]  # (heads, 1, K, 2)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.expand(heads, num_points, per_ref, 2).flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def forward(self, query: Tensor, reference: Tensor, bev: Tensor) -> Tensor:
        """`query` (N, C), `reference` (N, N_p, 2) in [0, 1], `bev` (C_bev, H, W) -> (N, C)."""
        count, channels = query.shape
        heads, samples = self.heads, self.num_points * self.per_ref
        _, height, width = bev.shape
        value = self.value_proj(bev.flatten(1).T).T.reshape(heads, channels // heads, height, width)
        offsets = self.sampling_offsets(query).view(count, heads, self.num_points, self.per_ref, 2)
        offsets = offsets * query.new_tensor([1.0 / width, 1.0 / height])  # BEV cells -> [0, 1]
        location = reference[:, None, :, None, :] + offsets  # (N, heads, N_p, K, 2)
        grid = (location * 2.0 - 1.0).permute(1, 0, 2, 3, 4).reshape(heads, count, samples, 2)
        sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        weights = self.attention_weights(query).view(count, heads, samples).softmax(-1)
        out = (sampled * weights.permute(1, 0, 2)[:, None]).sum(-1)  # (heads, C/h, N)
        return self.output_proj(out.reshape(channels, count).T)


class PointReadout(nn.Module):
    """Per-point refinement from what each point sees (the tiny preset's point head).

    The query-level head maps one C-wide query to all N_p offsets, so what point k sampled cannot be
    tied back to point k. Here each point `k` of query `i` reads a `window` x `window`-cell patch of
    `F_bev` centred on its reference point (bilinear), and one MLP shared by all points maps
    `patch_i,k W_p + q_i W_q + e_k` (`e_k`: a learned embedding of the point's index) to its offset.
    MapTR regresses each point from its own point query; MapQR gathers per-point features likewise.
    """

    def __init__(self, channels: int, bev_channels: int, num_points: int, window: int) -> None:
        super().__init__()
        self.window = window
        self.patch_proj = nn.Linear(window * window * bev_channels, channels)
        self.query_proj = nn.Linear(channels, channels)
        self.point_embedding = nn.Parameter(torch.randn(num_points, channels) * 0.02)
        self.head = MLP(channels, channels, 2, 2)
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)
        cells = torch.arange(window, dtype=torch.float32) - (window - 1) / 2.0
        dy, dx = torch.meshgrid(cells, cells, indexing="ij")
        self.register_buffer("cells", torch.stack([dx.flatten(), dy.flatten()], dim=-1), persistent=False)  # (K, 2)

    def patches(self, reference: Tensor, bev: Tensor) -> Tensor:
        """(N, N_p, K, C_bev): the `window` x `window` BEV cells around each reference point (bilinear,
        zero outside the grid), rows then columns, K = window^2."""
        count, num_points = reference.shape[:2]
        channels_bev, height, width = bev.shape
        cells = self.cells * reference.new_tensor([1.0 / width, 1.0 / height])  # (K, 2) in [0, 1] units
        location = reference[:, :, None, :] + cells[None, None]  # (N, N_p, K, 2)
        grid = (location * 2.0 - 1.0).reshape(1, count, num_points * len(cells), 2)
        sampled = F.grid_sample(bev[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]
        return sampled.view(channels_bev, count, num_points, len(cells)).permute(1, 2, 3, 0)

    def projected_patches(self, reference: Tensor, bev: Tensor) -> Tensor:
        """(N, N_p, C): `patch_proj` of each point's patch, `patches(...).flatten(2) W_p^T + b_p`, computed
        without the patches.

        The window's cells sit whole cells apart, so every cell of a point's patch is sampled with the same
        bilinear weights: the projection of the patch is the bilinear sample, at the reference point, of
        the BEV convolved with `W_p` as a `window` x `window` kernel. The convolution is padded by
        `window - 1` cells so that the corners a sample reads outside the grid (where the patch cells read
        zeros) hold what the patch projection computes there.
        For 100 queries x 20 points that is one small convolution instead of 2,000 9-cell patches."""
        count, num_points = reference.shape[:2]
        channels_bev, height, width = bev.shape
        window, pad = self.window, self.window - 1
        kernel = self.patch_proj.weight.view(-1, window, window, channels_bev).permute(0, 3, 1, 2)
        projected = F.conv2d(bev[None], kernel, padding=pad)  # (1, C, H + window - 1, W + window - 1)
        # the padded map's cell i is the grid's cell i - (window - 1) / 2: rescale [0, 1] to its extent
        margin = (window - 1) / 2.0
        scale = reference.new_tensor([width / (width + 2.0 * margin), height / (height + 2.0 * margin)])
        shift = reference.new_tensor([margin / (width + 2.0 * margin), margin / (height + 2.0 * margin)])
        grid = ((reference * scale + shift) * 2.0 - 1.0).reshape(1, count, num_points, 2)
        sampled = F.grid_sample(projected, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]
        # the bias after the sampling: a point whose corners lie beyond the padded map (only outside the
        # ROI) samples zeros there, as its patch does, and keeps the bias
        return sampled.permute(1, 2, 0) + self.patch_proj.bias  # (N, N_p, C)

    def forward(self, query: Tensor, reference: Tensor, bev: Tensor) -> Tensor:
        """`query` (N, C), `reference` (N, N_p, 2) in [0, 1], `bev` (C_bev, H, W) -> offsets (N, N_p, 2)
        in inverse-sigmoid space."""
        hidden = self.projected_patches(reference, bev) + self.query_proj(query)[:, None]
        return self.head(F.relu(hidden + self.point_embedding[None]))


class DecoderLayer(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        channels = config.decoder_channels
        self.self_attention = nn.MultiheadAttention(channels, config.decoder_heads, dropout=config.dropout,
                                                    batch_first=True)
        self.norm1 = nn.LayerNorm(channels)
        self.cross_attention = PointDeformableAttention(channels, config.bev_channels, config.decoder_heads,
                                                        config.num_points, config.decoder_points_per_ref)
        self.norm2 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, config.decoder_ffn_channels), nn.ReLU(inplace=True),
                                 nn.Dropout(config.dropout), nn.Linear(config.decoder_ffn_channels, channels))
        self.norm3 = nn.LayerNorm(channels)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, query: Tensor, position: Tensor, reference: Tensor, bev: Tensor,
                attention_mask: Tensor | None = None) -> Tensor:
        """`attention_mask` (N, N) bool: True where query i must not attend to query j."""
        q = (query + position)[None]
        attended = self.self_attention(q, q, query[None], attn_mask=attention_mask, need_weights=False)[0][0]
        query = self.norm1(query + self.dropout(attended))
        query = self.norm2(query + self.dropout(self.cross_attention(query + position, reference, bev)))
        return self.norm3(query + self.dropout(self.ffn(query)))


def initial_segments(count: int, num_points: int, length: float = 0.2) -> Tensor:
    """(count, N_p, 2) straight segments of `length` (ROI-normalised) with centres on a square grid
    over [0.1, 0.9]^2 and directions turning by the golden angle from one to the next: every part of
    the ROI and every direction has a query near it from the first step (a query's points drawn
    independently around the ROI's middle, the default, are no line at all)."""
    side = int(math.ceil(math.sqrt(count)))
    grid = (torch.arange(side, dtype=torch.float32) + 0.5) / side * 0.8 + 0.1
    cy, cx = torch.meshgrid(grid, grid, indexing="ij")
    centres = torch.stack([cx.flatten(), cy.flatten()], dim=-1)[:count]
    angles = torch.arange(count, dtype=torch.float32) * math.pi * (3.0 - math.sqrt(5.0))
    directions = torch.stack([angles.cos(), angles.sin()], dim=-1)
    steps = torch.linspace(-0.5, 0.5, num_points)[None, :, None] * length
    return (centres[:, None, :] + steps * directions[:, None, :]).clamp(0.02, 0.98)


class MapDecoder(nn.Module):
    """`decoder_layers` layers over detection + track queries, with per-layer heads."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        channels, num_points = config.decoder_channels, config.num_points
        self.query_embedding = nn.Embedding(config.num_queries, channels)
        self.aux_embedding = nn.Embedding(config.aux_queries, channels) if config.aux_queries else None
        self.reference_init = nn.Linear(channels, num_points * 2)
        self.segment_logits = None
        if config.decoder_segment_init:  # start from short straight segments tiling the ROI (see `initial_segments`)
            nn.init.zeros_(self.reference_init.weight)
            nn.init.zeros_(self.reference_init.bias)
            total = config.num_queries + config.aux_queries
            self.segment_logits = nn.Parameter(inverse_sigmoid(initial_segments(total, num_points)))
        self.seeder = None
        if config.seed_per_class:  # the first queries start where a dense BEV head sees lines (`seeding`)
            self.seeder = QuerySeeder(config.bev_channels, channels, config.num_classes, config.seed_per_class,
                                      config.seed_radius, config.seed_length_m)
        self.dn_embedding = nn.Embedding(config.num_classes, channels) if config.denoise_groups else None
        self.position_mlp = MLP(num_points * 2, channels, channels)
        self.layers = nn.ModuleList(DecoderLayer(config) for _ in range(config.decoder_layers))
        self.class_heads = nn.ModuleList(nn.Linear(channels, config.num_classes) for _ in self.layers)
        window = config.decoder_point_window
        if window:
            self.point_heads = nn.ModuleList(PointReadout(channels, config.bev_channels, num_points, window)
                                             for _ in self.layers)
        else:
            self.point_heads = nn.ModuleList(MLP(channels, channels, num_points * 2, 3) for _ in self.layers)
            for head in self.point_heads:
                nn.init.zeros_(head[-1].weight)
                nn.init.zeros_(head[-1].bias)
        for head in self.class_heads:
            nn.init.constant_(head.bias, -4.6)  # p = 0.01: focal-loss prior

    def detection_references(self, aux: bool = False) -> Tensor:
        """(N_q, N_p, 2) initial reference points of the detection queries (`aux`: of the one-to-many group)."""
        weight = self.aux_embedding.weight if aux else self.query_embedding.weight
        logits = self.reference_init(weight).view(weight.shape[0], self.config.num_points, 2)
        if self.segment_logits is not None:
            first = self.config.num_queries if aux else 0
            logits = logits + self.segment_logits[first:first + weight.shape[0]]
        return self.from_unit(logits.sigmoid())

    def to_unit(self, points: Tensor) -> Tensor:
        """ROI-normalised points -> the sigmoid's (0, 1): `[-m, 1 + m]` (`m`: `decoder_point_margin`) onto it.

        A GT element cut by the ROI ends on its edge (a quarter of the demo's line ends), where a plain
        sigmoid saturates: its point stops ~1% of the ROI short, with 1% of the gradient. With a margin
        the edge is an ordinary value of the sigmoid (m = 0: the identity, MapTracker)."""
        margin = self.config.decoder_point_margin
        return points if margin == 0 else (points + margin) / (1.0 + 2.0 * margin)

    def from_unit(self, unit: Tensor) -> Tensor:
        """Inverse of `to_unit`."""
        margin = self.config.decoder_point_margin
        return unit if margin == 0 else unit * (1.0 + 2.0 * margin) - margin

    def forward(self, bev: Tensor, track_queries: Tensor, track_references: Tensor, *,
                with_aux: bool = False, denoise: DenoisingQueries | None = None) -> DecoderOutput:
        """`bev` (C_bev, H, W); `track_queries` (T, C); `track_references` (T, N_p, 2) -> all N_q + T.

        `with_aux` (training, when the config has `aux_queries`): MapTRv2's one-to-many group runs
        beside them, in the same layers but masked off in self-attention (neither group sees the
        other), and comes back in `aux_points` / `aux_logits`. `denoise` (training, when the config
        has `denoise_groups`): the denoising groups, masked likewise (`denoising.group_mask`), back in
        `dn_points` / `dn_logits`."""
        detection_query, detection_reference = self.query_embedding.weight, self.detection_references()
        dense = None
        if self.seeder is not None:
            dense, content, seeded = self.seeder(bev, self.config.num_points, self.config.bev_cell_m, self.config.roi)
            count = len(seeded)
            detection_query = torch.cat([detection_query[:count] + content, detection_query[count:]])
            detection_reference = torch.cat([seeded, detection_reference[count:]])
        query = torch.cat([detection_query, track_queries], dim=0)
        reference = torch.cat([detection_reference, track_references], dim=0)
        main = query.shape[0]
        groups = [torch.zeros(main, dtype=torch.long, device=query.device)]
        aux_count = 0
        if with_aux and self.aux_embedding is not None:
            aux_count = self.aux_embedding.weight.shape[0]
            query = torch.cat([query, self.aux_embedding.weight], dim=0)
            reference = torch.cat([reference, self.detection_references(aux=True)], dim=0)
            groups.append(torch.full((aux_count,), -1, dtype=torch.long, device=query.device))
        dn = denoise if denoise is not None and len(denoise) > 0 else None
        if dn is not None and self.dn_embedding is not None:
            query = torch.cat([query, self.dn_embedding(dn.class_ids)], dim=0)
            reference = torch.cat([reference, dn.references], dim=0)
            groups.append(dn.group)
        else:
            dn = None
        mask = group_mask(torch.cat(groups)) if len(groups) > 1 else None
        count = query.shape[0]
        points, logits = [], []
        for layer, class_head, point_head in zip(self.layers, self.class_heads, self.point_heads):
            position = self.position_mlp(reference.flatten(1))
            query = layer(query, position, reference, bev, mask)
            if self.config.decoder_point_window:
                delta = point_head(query, reference, bev)
            else:
                delta = point_head(query).view(count, self.config.num_points, 2)
            refined = self.from_unit((inverse_sigmoid(self.to_unit(reference)) + delta).sigmoid())
            points.append(refined)
            logits.append(class_head(query))
            reference = refined.detach()
        all_points, all_logits = torch.stack(points), torch.stack(logits)
        aux_end = main + aux_count
        return DecoderOutput(
            points=all_points[:, :main], logits=all_logits[:, :main], queries=query[:main],
            aux_points=all_points[:, main:aux_end] if aux_count else None,
            aux_logits=all_logits[:, main:aux_end] if aux_count else None, dense_logits=dense,
            dn_points=None if dn is None else all_points[:, aux_end:],
            dn_logits=None if dn is None else all_logits[:, aux_end:], dn_gt_index=None if dn is None else dn.gt_index)
