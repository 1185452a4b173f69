"""`CityConfig`: every knob of the city fusion (GlobalMapNet's map builder, plus evidence), one frozen record."""

from __future__ import annotations

from dataclasses import dataclass, field

from histrackmap.types import Roi

SPLICES = ("average", "replace")


@dataclass(frozen=True)
class CityConfig:
    """How scene global maps fold into one city map (lengths in metres of the location's frame).

    Defaults follow GlobalMapNet's evaluation config (`nusc_newsplit_480_60x30_24e_global_eval.py`):
    match thresholds per class (ped crossing 0.5, divider 1.0, boundary 2.0) on the two-way mean
    point-to-line distance of `sample_points` points, Hungarian per class; duplicates removed
    where the buffers (the same per-class distances) overlap with IoU > `dedup_iou`, higher score
    kept. Where we differ, by choice:

    splice: "replace" is GlobalMapNet's (the scene's element replaces the stretch of the city
        element it projects onto); "average" (default) stitches it in with the running mean of
        `histrackmap.merge.lines.stitch`, each vertex weighted by the drives averaged into it, so
        a street driven N times is the mean of N drives, not the last one.
    simplify_m: Douglas-Peucker after each splice (GlobalMapNet 1.0 m; 0.2 m here, the GT's own
        tolerance, so that a curve is not flattened by a metre).
    roi: the frames' ROI (the scene's driven area is the union of its frames' ROI boxes).
    seen_fraction: a city element counts as driven past by a scene when at least this fraction of
        its length lies inside the scene's driven area.
    drop_after_unseen, drop_unseen_ratio: an element driven past unseen at least
        `drop_after_unseen` times, and more than `drop_unseen_ratio` x its times observed, is dropped.
    """

    match_distance_m: tuple[float, float, float] = (0.5, 1.0, 2.0)  # by class id: ped, divider, boundary
    sample_points: int = 100
    dedup_buffer_m: tuple[float, float, float] = (0.5, 1.0, 2.0)
    dedup_iou: float = 0.1
    splice: str = "average"
    simplify_m: float = 0.2
    roi: Roi = field(default_factory=Roi)
    seen_fraction: float = 0.5
    drop_after_unseen: int = 3
    drop_unseen_ratio: float = 1.0

    def __post_init__(self) -> None:
        for name in ("match_distance_m", "dedup_buffer_m"):
            values = getattr(self, name)
            if len(values) != 3 or not all(v > 0 for v in values):
                raise ValueError(f"CityConfig.{name} needs 3 positive values (ped, divider, boundary), got {values}")
        if self.sample_points < 2:
            raise ValueError(f"CityConfig.sample_points must be >= 2, got {self.sample_points}")
        if not 0.0 < self.dedup_iou < 1.0:
            raise ValueError(f"CityConfig.dedup_iou must be in (0, 1), got {self.dedup_iou}")
        if self.splice not in SPLICES:
            raise ValueError(f"CityConfig.splice must be one of {SPLICES}, got {self.splice!r}")
        if self.simplify_m < 0:
            raise ValueError(f"CityConfig.simplify_m must be >= 0, got {self.simplify_m}")
        if not 0.0 < self.seen_fraction <= 1.0:
            raise ValueError(f"CityConfig.seen_fraction must be in (0, 1], got {self.seen_fraction}")
        if self.drop_after_unseen < 1 or self.drop_unseen_ratio < 0:
            raise ValueError("CityConfig.drop_after_unseen must be >= 1 and drop_unseen_ratio >= 0")
