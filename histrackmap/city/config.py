"""`CityConfig`: every knob of the city fusion (GlobalMapNet's map builder, plus evidence), one frozen record."""

from __future__ import annotations

from dataclasses import dataclass

from histrackmap.types import ROI_60X30, Roi

SPLICES = ("average", "mean", "replace")
SCORES = ("length", "evidence")
DEDUPS = ("covered", "iou")


@dataclass(frozen=True)
class CityConfig:
    """How scene global maps fold into one city map (lengths in metres of the location's frame).

    Defaults follow GlobalMapNet's evaluation config (`nusc_newsplit_480_60x30_24e_global_eval.py`):
    match thresholds per class (ped crossing 0.5, divider 1.0, boundary 2.0) on the two-way mean
    point-to-line distance of `sample_points` points, Hungarian per class. Where we differ, by
    choice and by measurement:

    splice: "replace" (default) is GlobalMapNet's: the scene's element replaces the stretch of the
        city element it projects onto. "average" stitches it in with the running mean of
        `histrackmap.merge.lines.stitch`, each vertex weighted by the drives averaged into it (a
        street driven N times is the mean of N drives); measured on the demo with the GT replayed
        (simulate, noise 0), AV2 city G-mAP 0.92 with "replace" against 0.74 with "average"
        (its stitch loses part of a long boundary), nuScenes 0.996 both: not the default yet.
        "mean" (`splice.mean_splice`): "replace"'s extent with the drives averaged where the lines
        run together (within `mean_reach_m`): a street driven N times is the mean of N drives.
    score: "length" (GlobalMapNet's length-weighted mean) or "evidence" (noisy-or over the drives
        that saw the element: seen by more drives, ranked higher).
    absorb: a scene element left unmatched by the one-to-one Hungarian match that still lies within
        the class's match distance of a city element is spliced into it (its geometry only: the
        drive counts once) instead of starting a duplicate (a scene map with two pieces along one
        street; GlobalMapNet starts a new element).
    dedup: duplicates removed, the higher score kept. GlobalMapNet's rule is `dedup="iou"`, buffers
        by class (0.5 / 1.0 / 2.0 m), IoU > 0.1: on the demo's GT replayed as predictions it
        removes 6 of one scene's 19 elements (parallel boundaries a few metres apart overlap by
        IoU > 0.1 with 2 m buffers). Default `dedup="covered"`: the lower one goes when more
        than `dedup_covered` of its `dedup_covered_buffer_m` buffer lies in the higher one's.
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
    dedup: str = "covered"
    dedup_buffer_m: tuple[float, float, float] = (0.5, 1.0, 2.0)  # "iou" (GlobalMapNet)
    dedup_iou: float = 0.1  # "iou"
    dedup_covered_buffer_m: float = 0.5  # "covered"
    dedup_covered: float = 0.5  # "covered"
    splice: str = "replace"
    mean_reach_m: float = 2.0
    score: str = "length"
    absorb: bool = False
    simplify_m: float = 0.2
    roi: Roi = ROI_60X30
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
        if self.dedup not in DEDUPS:
            raise ValueError(f"CityConfig.dedup must be one of {DEDUPS}, got {self.dedup!r}")
        if not (0.0 < self.dedup_covered <= 1.0 and self.dedup_covered_buffer_m > 0):
            raise ValueError("CityConfig.dedup_covered must be in (0, 1] and dedup_covered_buffer_m > 0")
        if not 0.0 < self.dedup_iou < 1.0:
            raise ValueError(f"CityConfig.dedup_iou must be in (0, 1), got {self.dedup_iou}")
        if self.splice not in SPLICES:
            raise ValueError(f"CityConfig.splice must be one of {SPLICES}, got {self.splice!r}")
        if self.score not in SCORES:
            raise ValueError(f"CityConfig.score must be one of {SCORES}, got {self.score!r}")
        if not self.mean_reach_m > 0:
            raise ValueError(f"CityConfig.mean_reach_m must be > 0, got {self.mean_reach_m}")
        if self.simplify_m < 0:
            raise ValueError(f"CityConfig.simplify_m must be >= 0, got {self.simplify_m}")
        if not 0.0 < self.seen_fraction <= 1.0:
            raise ValueError(f"CityConfig.seen_fraction must be in (0, 1], got {self.seen_fraction}")
        if self.drop_after_unseen < 1 or self.drop_unseen_ratio < 0:
            raise ValueError("CityConfig.drop_after_unseen must be >= 1 and drop_unseen_ratio >= 0")
