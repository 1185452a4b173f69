"""`TrackerConfig`: every knob of the history-map tracker, frozen and self-validating."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from histrackmap.geometry.raster import BevGrid


@dataclass(frozen=True)
class TrackerConfig:
    """History-map tracker settings (docs/model.md steps 3-5; paper Sec. 3.2).

    - `decay_lambda`: history decay per frame, `M_i = max(lambda * Warp(M_i), Raster(P) * S)`.
    - `tau_det`: an unmatched prediction with score >= tau_det starts a track.
    - `tau_track`: a matched prediction with score < tau_track ends its track (it keeps the track's id
      as the track's last observation; the map is not updated and is removed).
    - `tau_map`: valid history cells are `Warp(M_i) > tau_map` (before this frame's decay).
    - `tau_assoc`: cells used for association are `Warp(M_i) > tau_assoc`; None (default) uses
      `tau_map`, i.e. docs/model.md's valid cells. Note that then a track born with a score in
      [tau_det, tau_map) has no valid cell and cannot be found again (a new id follows); a lower
      `tau_assoc` (e.g. 0.3) avoids that.
    - `min_overlap`: a (track, prediction) pair may match only when their overlap coefficient
      `|assoc cells & raster cells| / min(|assoc cells|, |raster cells|)` is at least this.
    - `raster_thickness_px`: cv2 thickness of `Raster(P)` (2 draws lines 3 cells = 1.8 m wide).
    - `pose_noise_t_m` / `pose_noise_r_rad`: standard deviations of Gaussian noise added to the
      frame-to-frame motion that warps the history maps (per axis for translation), drawn from a
      generator seeded by (`seed`, scene id). 0 / 0 is exact.
    - `num_points`: the track's stored polyline has this many points (a prediction with as many is
      stored as given, others are resampled evenly by arc length).
    - `grid`: the BEV grid of the maps (default 60x30 at 0.6 m = 50x100; for the 100x50 ROI use
      `BevGrid.for_roi(ROI_100X50)`, 0.5 m cells = 100x200, MapTracker's).
    - `max_missed_frames`: how many consecutive frames one of the tracker's own tracks may go
      unmatched and live on (its map decaying, its id kept for a later match). 0 (default) is the
      paper's rule: a track nobody matched ends. Model-id tracks always follow the model.
    - `min_score`: `track_scene` gives the tracker only the predictions with score >= this; None
      (default) is `min(tau_det, tau_track)`, the lowest score that can start or continue a track.
      A file that holds every query of a network (scores down to 0) would otherwise end good tracks
      with its noise queries (a matched prediction under tau_track ends its track). 0 feeds all.
    - `keep_untracked`: what `track_scene` does with predictions that belong to no track (under
      `min_score`, or under tau_det and matched by none): keep them with a null `track_id` (default:
      an untracked detection, scored by mAP, not by C-mAP or the merge) or drop them.
    """

    decay_lambda: float = 0.95
    tau_det: float = 0.4
    tau_track: float = 0.5
    tau_map: float = 0.5
    tau_assoc: float | None = None
    min_overlap: float = 0.1
    raster_thickness_px: int = 2
    pose_noise_t_m: float = 0.0
    pose_noise_r_rad: float = 0.0
    seed: int = 0
    num_points: int = 20
    min_score: float | None = None
    keep_untracked: bool = True
    max_missed_frames: int = 0
    grid: BevGrid = field(default_factory=BevGrid)

    def __post_init__(self) -> None:
        if not 0.0 < self.decay_lambda <= 1.0:
            raise ValueError(f"TrackerConfig.decay_lambda must be in (0, 1], got {self.decay_lambda}")
        for name in ("tau_det", "tau_track", "tau_map", "tau_assoc", "min_overlap", "min_score"):
            value = getattr(self, name)
            if value is None and name in ("tau_assoc", "min_score"):
                continue
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"TrackerConfig.{name} must be in [0, 1], got {value}")
        if self.min_overlap <= 0.0:
            raise ValueError("TrackerConfig.min_overlap must be > 0 (a pair with no overlap never matches)")
        if self.raster_thickness_px < 1:
            raise ValueError(f"TrackerConfig.raster_thickness_px must be >= 1, got {self.raster_thickness_px}")
        if self.pose_noise_t_m < 0.0 or self.pose_noise_r_rad < 0.0:
            raise ValueError("TrackerConfig pose noise standard deviations must be >= 0, got "
                             f"{self.pose_noise_t_m} m / {self.pose_noise_r_rad} rad")
        if self.max_missed_frames < 0:
            raise ValueError(f"TrackerConfig.max_missed_frames must be >= 0, got {self.max_missed_frames}")
        if self.num_points < 2:
            raise ValueError(f"TrackerConfig.num_points must be >= 2, got {self.num_points}")

    @property
    def association_threshold(self) -> float:
        return self.tau_map if self.tau_assoc is None else self.tau_assoc

    @property
    def input_score_min(self) -> float:
        """Predictions under this score never reach the tracker (`min_score`, or min(tau_det, tau_track))."""
        return min(self.tau_det, self.tau_track) if self.min_score is None else self.min_score

    @property
    def has_pose_noise(self) -> bool:
        return self.pose_noise_t_m > 0.0 or self.pose_noise_r_rad > 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (for artifact manifests and cache keys)."""
        out = asdict(self)
        out["grid"] = {"x_extent_m": self.grid.roi.x_extent_m, "y_extent_m": self.grid.roi.y_extent_m,
                       "cell_m": self.grid.cell_m}
        return out


PAPER_POSE_NOISE = {
    "realistic": (0.1, 0.01),
    "strong": (0.2, 0.02),
}
"""The paper's robustness study: (translation sigma m, rotation sigma rad)."""
