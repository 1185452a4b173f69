"""`ModelConfig`: every size and threshold of the HisTrackMap network, frozen and self-validating.

Two presets (docs/model.md):

- `ModelConfig.paper()`: the published configuration (MapTracker's sizes plus HisTrackMap's
  thresholds): ResNet-50 + FPN (3 levels, 256 channels), 480x800 images, BEV 50x100 (0.6 m cells
  over 60x30 m) with 256 channels, 2 BEVFormer layers (4 pillar heights, 8 points per level),
  MapDecoder with N_q = 100 queries of width C = 512, 6 layers, 8 heads, N_p = 20 points;
  tau_det 0.4, tau_track 0.5, tau_map 0.5, lambda 0.95.
- `ModelConfig.tiny()`: the same network, narrow and shallow, at low resolution, so that it trains
  and runs on 2 CPU cores (one basic block per ResNet stage, 32-channel BEV of 25x50 cells,
  the paper's 100 queries but of width 64, 2 decoder layers). The decoder's cross-attention is
  local (each query samples the BEV around its own points), so the query count is not a size to
  shrink: with 20 queries (a demo frame has 6 GT elements on average, up to 15) each query had to
  cover a large part of the ROI, and the demo network scored half the mAP (issue 8).

Override single fields with `dataclasses.replace(ModelConfig.tiny(), num_queries=10)`; the
checkpoint sidecar stores `to_dict()` and rebuilds it with `from_dict`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from histrackmap.geometry.raster import BevGrid
from histrackmap.types import NUM_CLASSES, Roi

IMAGE_MEAN_RGB = (123.675, 116.28, 103.53)
IMAGE_STD_RGB = (58.395, 57.12, 57.375)

RIGS = ("nuscenes", "av2")
PAPER_IMAGE_SIZE = {"nuscenes": (480, 800), "av2": (608, 608)}  # (height, width), MapTracker's configs
TINY_IMAGE_SIZE = {"nuscenes": (96, 160), "av2": (128, 128)}
# Pillar heights of the tiny preset, around the road surface (nuScenes' ego origin is on it, AV2's rear
# axle 0.33 m above it): map elements lie on the ground, and BEVFormer's (-2.5, -0.17, 2.17, 4.5) m put
# two of four points above the horizon and one at 0.38 of the distance (issue 16, benchmarks/bev_pretrain.py).
TINY_PILLAR_HEIGHTS_M = (-0.6, -0.3, 0.0, 0.3)


def _rig_image_size(rig: str, table: dict[str, tuple[int, int]]) -> tuple[int, int]:
    if rig not in table:
        raise ValueError(f"unknown camera rig {rig!r} (known: {', '.join(RIGS)})")
    return table[rig]


@dataclass(frozen=True)
class ModelConfig:
    """Architecture, input geometry and tracking thresholds of one HisTrackMap network."""

    name: str = "custom"
    # ---- input images (every camera is resized to this; intrinsics scaled accordingly)
    image_height: int = 480
    image_width: int = 800
    # ---- backbone: ResNet-style (GroupNorm, random init) + FPN over stages 2..4 (strides 8, 16, 32)
    backbone_bottleneck: bool = True  # True: ResNet-50 bottleneck blocks; False: basic blocks
    backbone_depths: tuple[int, int, int, int] = (3, 4, 6, 3)
    backbone_stem_channels: int = 64
    backbone_widths: tuple[int, int, int, int] = (64, 128, 256, 512)  # bottleneck outputs are 4x
    norm_groups: int = 32
    backbone_norm: str = "group"  # "group" (trained from scratch) or "frozen_batch" (pretrained, --backbone-weights)
    fpn_channels: int = 256
    # ---- BEV: grid over the ROI, BEVFormer-style spatial cross-attention, BEV memory
    roi_x_m: float = 60.0
    roi_y_m: float = 30.0
    bev_cell_m: float = 0.6
    bev_channels: int = 256
    bev_layers: int = 2
    bev_heads: int = 8
    pillar_heights_m: tuple[float, ...] = (-2.5, -1.0 / 6.0, 13.0 / 6.0, 4.5)  # BEVFormer's 4 bin centres of z in [-3, 5] m
    bev_points_per_level: int = 8
    bev_ffn_channels: int = 512
    use_bev_memory: bool = True
    # ---- MapDecoder
    num_queries: int = 100
    num_points: int = 20
    num_classes: int = NUM_CLASSES
    decoder_channels: int = 512
    decoder_layers: int = 6
    decoder_heads: int = 8
    decoder_points_per_ref: int = 1  # sampling offsets around each of the N_p reference points, per head
    decoder_ffn_channels: int = 1024
    decoder_point_window: int = 0  # 0: points from an MLP on the query (MapTracker); k: per-point k x k BEV patch
    decoder_point_margin: float = 0.0  # points are sigmoid outputs spanning [-m, 1 + m] of the ROI (0: [0, 1], MapTracker)
    decoder_segment_init: bool = False  # detection queries start as straight segments tiling the ROI
    track_reference_margin: float = 0.0  # track reference points clamped to [m, 1 - m] (0: to the ROI, MapTracker)
    track_reference_resample: bool = False  # ... or cut to their part inside and resampled (`geometry.resample_inside`)
    aux_queries: int = 0  # MapTRv2's one-to-many queries, training only (0: none, MapTracker)
    aux_repeats: int = 6  # ... each GT instance repeated this many times for them
    seed_per_class: int = 0  # > 0: 3 x this many detection queries start at a dense BEV head's line cells (`seeding`)
    seed_radius: int = 2  # ... cells a seed suppresses around it (and its direction window's half size)
    seed_length_m: float = 6.0  # ... length of a seeded query's initial segment
    denoise_groups: int = 0  # > 0: this many noised copies of the GT as extra queries in training (`denoising`)
    denoise_shift_m: float = 1.5  # ... each copy shifted by up to this per axis
    denoise_point_m: float = 0.5  # ... and each point jittered by Gaussian noise of this
    denoise_label_flip: float = 0.2  # ... its class label replaced by another with this probability
    dropout: float = 0.1
    # ---- Map-Trajectory Prior Fusion
    use_class_embedding: bool = True
    use_pv_prior: bool = True
    use_bev_prior: bool = True
    fusion_heads: int = 8
    fusion_max_samples: int = 256  # per track and per prior (BEV cells / PV samples), evenly subsampled
    # ---- tracking (paper Sec. 3.2)
    tau_det: float = 0.4
    tau_track: float = 0.5
    tau_map: float = 0.5
    decay_lambda: float = 0.95
    history_thickness_px: int = 2  # cv2 thickness of Raster(P) on the BEV grid (2: 3 cells wide)
    duplicate_m: float = 1.5  # a query within this chamfer distance of a kept one of its class is suppressed (0: off)
    inherit_m: float = 3.0  # a newborn within this chamfer distance of an ending track's references continues it (0: off)

    def __post_init__(self) -> None:
        positive = ("image_height", "image_width", "backbone_stem_channels", "norm_groups", "fpn_channels",
                    "bev_channels", "bev_layers", "bev_heads", "bev_points_per_level", "bev_ffn_channels",
                    "num_queries", "decoder_channels", "decoder_layers", "decoder_heads", "decoder_points_per_ref",
                    "decoder_ffn_channels", "fusion_heads", "fusion_max_samples", "history_thickness_px")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.image_height % 32 or self.image_width % 32:
            raise ValueError(f"ModelConfig image size must be a multiple of 32 (ResNet stride), got "
                             f"{self.image_height}x{self.image_width}")
        if len(self.backbone_depths) != 4 or len(self.backbone_widths) != 4 or min(self.backbone_depths) < 1:
            raise ValueError(f"ModelConfig.backbone_depths / widths need 4 stages of >= 1 block, got "
                             f"{self.backbone_depths} / {self.backbone_widths}")
        for name, channels, groups in (("bev_channels", self.bev_channels, self.bev_heads),
                                       ("decoder_channels", self.decoder_channels, self.decoder_heads),
                                       ("decoder_channels", self.decoder_channels, self.fusion_heads)):
            if channels % groups:
                raise ValueError(f"ModelConfig.{name} ({channels}) must be divisible by its heads ({groups})")
        for width in (self.backbone_stem_channels, self.fpn_channels, *self.backbone_widths):
            if width % min(self.norm_groups, width):
                raise ValueError(f"ModelConfig: width {width} is not divisible into {self.norm_groups} norm groups")
        if self.backbone_norm not in ("group", "frozen_batch"):
            raise ValueError(f"ModelConfig.backbone_norm must be 'group' or 'frozen_batch', got {self.backbone_norm!r}")
        if len(self.pillar_heights_m) < 1:
            raise ValueError("ModelConfig.pillar_heights_m needs at least one height")
        if self.decoder_point_window < 0 or (self.decoder_point_window and self.decoder_point_window % 2 == 0):
            raise ValueError(f"ModelConfig.decoder_point_window must be 0 or odd, got {self.decoder_point_window}")
        if not 0.0 <= self.decoder_point_margin < 0.5:
            raise ValueError(f"ModelConfig.decoder_point_margin must be in [0, 0.5), got {self.decoder_point_margin}")
        if not 0.0 <= self.track_reference_margin < 0.5:
            raise ValueError(f"ModelConfig.track_reference_margin must be in [0, 0.5), got {self.track_reference_margin}")
        if self.aux_queries < 0 or self.aux_repeats < 1:
            raise ValueError(f"ModelConfig needs aux_queries >= 0 and aux_repeats >= 1, got "
                             f"{self.aux_queries} / {self.aux_repeats}")
        if self.seed_per_class < 0 or self.seed_per_class * self.num_classes > self.num_queries:
            raise ValueError(f"ModelConfig.seed_per_class must be in [0, num_queries / {self.num_classes}], got "
                             f"{self.seed_per_class}")
        if self.seed_radius < 0 or self.seed_length_m <= 0:
            raise ValueError(f"ModelConfig needs seed_radius >= 0 and seed_length_m > 0, got {self.seed_radius} / "
                             f"{self.seed_length_m}")
        if self.denoise_groups < 0 or self.denoise_shift_m < 0 or self.denoise_point_m < 0 \
                or not 0.0 <= self.denoise_label_flip <= 1.0:
            raise ValueError(f"ModelConfig needs denoise_groups, denoise_shift_m, denoise_point_m >= 0 and "
                             f"denoise_label_flip in [0, 1], got {self.denoise_groups} / {self.denoise_shift_m} / "
                             f"{self.denoise_point_m} / {self.denoise_label_flip}")
        if self.num_points < 3:
            raise ValueError(f"ModelConfig.num_points must be >= 3, got {self.num_points}")
        if self.num_classes != NUM_CLASSES:
            raise ValueError(f"ModelConfig.num_classes must be {NUM_CLASSES} (ped_crossing, divider, boundary)")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")
        for name in ("tau_det", "tau_track", "tau_map"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ModelConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.duplicate_m < 0.0 or self.inherit_m < 0.0:
            raise ValueError(f"ModelConfig.duplicate_m and inherit_m must be >= 0, got {self.duplicate_m} / {self.inherit_m}")
        if not 0.0 < self.decay_lambda <= 1.0:
            raise ValueError(f"ModelConfig.decay_lambda must be in (0, 1], got {self.decay_lambda}")
        BevGrid(self.roi, self.bev_cell_m)  # raises when the cells do not tile the ROI

    # ---- presets ---------------------------------------------------------------------------------
    @classmethod
    def paper(cls, roi: Roi | None = None, *, rig: str = "nuscenes") -> "ModelConfig":
        """The published sizes. `roi`: 60x30 (default, 0.6 m cells) or 100x50 (0.5 m cells); `rig`:
        the camera images, nuScenes' 6 cameras at 480x800 or AV2's 7 ring cameras at 608x608
        (MapTracker's image sizes)."""
        roi = roi or Roi()
        grid = BevGrid.for_roi(roi)
        height, width = _rig_image_size(rig, PAPER_IMAGE_SIZE)
        return cls(name="paper" if rig == "nuscenes" else f"paper-{rig}", image_height=height, image_width=width,
                   roi_x_m=roi.x_extent_m, roi_y_m=roi.y_extent_m, bev_cell_m=grid.cell_m)

    @classmethod
    def tiny(cls, roi: Roi | None = None, *, rig: str = "nuscenes") -> "ModelConfig":
        """Small enough to train and run on 2 CPU cores (same structure as `paper`); BEV cells twice
        the paper's (60x30: 1.2 m, 25x50; 100x50: 1.0 m, 50x100); images 96x160 (nuScenes) or
        128x128 (AV2, whose front camera is portrait). Departures measured on the demo (issue 16,
        README "The network and its training"): pillar heights around the road surface, the per-point
        BEV readout, detection queries starting as segments, track references clamped inside the ROI."""
        roi = roi or Roi()
        height, width = _rig_image_size(rig, TINY_IMAGE_SIZE)
        return cls(
            name="tiny" if rig == "nuscenes" else f"tiny-{rig}", image_height=height, image_width=width,
            roi_x_m=roi.x_extent_m, roi_y_m=roi.y_extent_m,
            bev_cell_m=2.0 * BevGrid.for_roi(roi).cell_m,
            backbone_bottleneck=False, backbone_depths=(1, 1, 1, 1), backbone_stem_channels=16,
            backbone_widths=(16, 32, 64, 64), norm_groups=8, fpn_channels=32, bev_channels=32, bev_layers=2, bev_heads=4, bev_points_per_level=4,
            bev_ffn_channels=64, num_queries=100, decoder_channels=64, decoder_layers=2, decoder_heads=4,
            decoder_ffn_channels=128, dropout=0.0, fusion_heads=4, fusion_max_samples=64,
            history_thickness_px=1, pillar_heights_m=TINY_PILLAR_HEIGHTS_M, decoder_point_window=3,
            decoder_segment_init=True, track_reference_margin=0.01,
        )

    # ---- derived ------------------------------------------------------------------------------------
    @property
    def roi(self) -> Roi:
        return Roi(self.roi_x_m, self.roi_y_m)

    @property
    def grid(self) -> BevGrid:
        """The BEV grid of F_bev and of the history maps (rows along y, columns along x)."""
        return BevGrid(self.roi, self.bev_cell_m)

    @property
    def bev_shape(self) -> tuple[int, int]:
        return self.grid.shape

    @property
    def backbone_out_channels(self) -> tuple[int, int, int]:
        """Channels of ResNet stages 2, 3, 4 (the FPN inputs)."""
        expansion = 4 if self.backbone_bottleneck else 1
        return tuple(width * expansion for width in self.backbone_widths[1:])  # type: ignore[return-value]

    # ---- serialisation --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (checkpoint sidecar, cache keys)."""
        out = asdict(self)
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        """Inverse of `to_dict`; unknown keys are an error (a newer checkpoint format)."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"ModelConfig: unknown field(s) {unknown}")
        values = {key: tuple(value) if isinstance(value, list) else value for key, value in data.items()}
        return cls(**values)
