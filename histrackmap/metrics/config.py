"""What a metrics run depends on: ROI thresholds, the chamfer protocol, G-mAP knobs (docs/metrics.md)."""

from __future__ import annotations

from dataclasses import dataclass, field

from histrackmap.types import ROI_60X30, Roi

METRIC_NAMES = ("map", "cmap", "gmap")
PROTOCOLS = ("maptracker", "maptr")
CMAP_TRACK_ID_MODES = ("auto", "never", "always")

# Chamfer thresholds (metres) by ROI, as MapTracker / StreamMapNet evaluate them.
CHAMFER_THRESHOLDS_M: dict[tuple[float, float], tuple[float, ...]] = {
    (60.0, 30.0): (0.5, 1.0, 1.5),
    (100.0, 50.0): (1.0, 1.5, 2.0),
}

GMAP_DISTANCE_THRESHOLDS_M = (0.25, 0.5, 0.75, 1.0)
GMAP_IOU_THRESHOLDS = (0.50, 0.55, 0.60, 0.65, 0.70, 0.75)

SHORT_CLASS = {0: "ped", 1: "div", 2: "bou"}  # the class suffix of every report column (AP_ped, n_gt_div, ...)

# Report names (docs/metrics.md, "Report names"): a metric's mean, and the prefix of its class APs.
# G-mAP's class APs are GmAP_<class>, never GAP_<class>: GAP is GlobalMapNet's metric (GMN_GAP_<class>).
REPORT_NAMES = {"map": ("mAP", "AP"), "cmap": ("CmAP", "CAP"), "gmap": ("GmAP", "GmAP")}
COUNT_KINDS = ("gt", "pred")  # n_gt_<class>: GT instances scored, n_pred_<class>: predictions scored


def count_columns() -> tuple[str, ...]:
    """n_gt_ped, n_gt_div, n_gt_bou, n_pred_ped, n_pred_div, n_pred_bou."""
    return tuple(f"n_{kind}_{short}" for kind in COUNT_KINDS for short in SHORT_CLASS.values())


class MetricsError(ValueError):
    """Bad metrics input or configuration. The message names the table, scene and field."""


def chamfer_thresholds(roi: Roi) -> tuple[float, ...]:
    """The ROI's chamfer thresholds; a ROI without a table is an error (never a silent default)."""
    key = (float(roi.x_extent_m), float(roi.y_extent_m))
    if key not in CHAMFER_THRESHOLDS_M:
        known = ", ".join(f"{x:g}x{y:g}" for x, y in CHAMFER_THRESHOLDS_M)
        raise MetricsError(f"no chamfer threshold table for ROI {roi.name} (known: {known})")
    return CHAMFER_THRESHOLDS_M[key]


@dataclass(frozen=True)
class MetricsConfig:
    """Everything a scene's metrics depend on besides the input tables (part of the cache key).

    `protocol`: "maptracker" (eval GT simplified, 200 points, nearest GT only) or "maptr"
    (100 points, pairs whose 2 m flat-cap buffers do not intersect are never matched).
    `cmap_derive_track_ids`: a null `track_id` marks an untracked detection (mAP only). "never"
    scores the rows with an id (the pipeline: its predict stage resolves ids); "auto" does the same
    where any row has an id and derives ids where all are null (the metrics CLI); "always" ignores
    given ids and derives them as MapTracker's C-mAP tool does.
    `gmap_segment_frames`: 0 scores G-mAP on the whole scene (the `global_map` given); N > 0 cuts
    the scene into segments of N frames and merges each segment's tracked predictions anew with
    `histrackmap.merge.merge_scene` (default MergeConfig); the records of the segments pool.
    """

    roi: Roi = ROI_60X30
    metrics: tuple[str, ...] = ("map", "cmap", "gmap")
    protocol: str = "maptracker"
    cmap_derive_track_ids: str = "auto"
    cmap_track_score_min: float = 0.4  # predictions tracked for C-mAP when ids are derived: score > this
    gmap_cell_m: float = 0.15
    gmap_num_points: int = 200
    gmap_tau_valid_m: float = 2.0
    gmap_distance_thresholds_m: tuple[float, ...] = GMAP_DISTANCE_THRESHOLDS_M
    gmap_iou_thresholds: tuple[float, ...] = GMAP_IOU_THRESHOLDS
    gmap_segment_frames: int = 0  # 0: the whole scene is one segment; N: segments of N frames, each merged anew
    chamfer_thresholds_m: tuple[float, ...] = field(default=())  # empty: the ROI's table

    def __post_init__(self) -> None:
        unknown = [m for m in self.metrics if m not in METRIC_NAMES]
        if unknown or not self.metrics:
            raise MetricsError(f"metrics must be a non-empty subset of {METRIC_NAMES}, got {self.metrics}")
        if self.protocol not in PROTOCOLS:
            raise MetricsError(f"unknown protocol {self.protocol!r} (known: {', '.join(PROTOCOLS)})")
        if self.cmap_derive_track_ids not in CMAP_TRACK_ID_MODES:
            raise MetricsError(f"cmap_derive_track_ids must be one of {CMAP_TRACK_ID_MODES}, "
                               f"got {self.cmap_derive_track_ids!r}")
        if not self.chamfer_thresholds_m:
            object.__setattr__(self, "chamfer_thresholds_m", chamfer_thresholds(self.roi))
        for name in ("chamfer_thresholds_m", "gmap_distance_thresholds_m", "gmap_iou_thresholds"):
            values = tuple(float(v) for v in getattr(self, name))
            if not values or any(v <= 0 for v in values) or list(values) != sorted(set(values)):
                raise MetricsError(f"{name} must be positive and strictly increasing, got {values}")
            object.__setattr__(self, name, values)
        if not (self.gmap_cell_m > 0 and self.gmap_num_points >= 2 and self.gmap_tau_valid_m >= 0):
            raise MetricsError("gmap_cell_m > 0, gmap_num_points >= 2 and gmap_tau_valid_m >= 0 are required")
        if self.gmap_segment_frames < 0:
            raise MetricsError(f"gmap_segment_frames must be >= 0, got {self.gmap_segment_frames}")

    @property
    def num_points(self) -> int:
        """Points per polyline for the chamfer distance: 200 (MapTracker) or 100 (MapTR)."""
        return 200 if self.protocol == "maptracker" else 100

    def to_dict(self) -> dict:
        return {
            "roi": self.roi.name, "metrics": list(self.metrics), "protocol": self.protocol,
            "cmap_derive_track_ids": self.cmap_derive_track_ids,
            "cmap_track_score_min": self.cmap_track_score_min,
            "chamfer_thresholds_m": list(self.chamfer_thresholds_m),
            "gmap_cell_m": self.gmap_cell_m, "gmap_num_points": self.gmap_num_points,
            "gmap_tau_valid_m": self.gmap_tau_valid_m,
            "gmap_distance_thresholds_m": list(self.gmap_distance_thresholds_m),
            "gmap_iou_thresholds": list(self.gmap_iou_thresholds),
            "gmap_segment_frames": self.gmap_segment_frames,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "MetricsConfig":
        return cls(
            roi=Roi.parse(data["roi"]), metrics=tuple(data["metrics"]), protocol=data["protocol"],
            cmap_derive_track_ids=data.get("cmap_derive_track_ids", "auto"),
            cmap_track_score_min=float(data.get("cmap_track_score_min", 0.4)),
            chamfer_thresholds_m=tuple(data["chamfer_thresholds_m"]),
            gmap_cell_m=float(data["gmap_cell_m"]), gmap_num_points=int(data["gmap_num_points"]),
            gmap_tau_valid_m=float(data["gmap_tau_valid_m"]),
            gmap_distance_thresholds_m=tuple(data["gmap_distance_thresholds_m"]),
            gmap_iou_thresholds=tuple(data["gmap_iou_thresholds"]),
            gmap_segment_frames=int(data.get("gmap_segment_frames", 0)),
        )
