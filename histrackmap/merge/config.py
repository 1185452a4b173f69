"""`MergeConfig`: every knob of the global merge (paper Sec. 3.4, MapTracker's Merge), one frozen record."""

from __future__ import annotations

from dataclasses import dataclass

CROSSING_MODES = ("hull", "union")
RESOLUTION_SIMPLIFY_M = 0.05  # a third of G-mAP's 0.15 m cell, a tenth of GAP's 0.5 m threshold


@dataclass(frozen=True)
class MergeConfig:
    """How tracked per-frame polylines become one global vector map per scene.

    Defaults are MapTracker's Merge rules; every length is in metres of the global frame.

    buffer_m: both lines of an overlap test are buffered by this (round caps); the overlap of an
        observation with a merged piece is area(buf(piece) & buf(obs)) / area(buf(obs)).
    boundary_skip_covered: a boundary observation whose overlap with a piece exceeds this is not
        averaged in (it still counts as a frame of that piece).
    extend_covered_boundaries: such a skipped observation may still lengthen the piece where it
        runs past the piece's ends (MapTracker drops it whole; a boundary whose end creeps a few
        centimetres per frame at the edge of the ROI would then never grow). False: drop it whole.
    crossing: how a ped-crossing track's observations become one polygon. "hull" (MapTracker's):
        the convex hull of all their points. "union": the union of the observed polygons (the
        largest part): a crossing that is not convex (two crossings the map unions into one, an L)
        keeps its shape, which the hull fills in.
    min_crossing_area_m2: a ped-crossing polygon smaller than this is dropped.
    simplify_m: Douglas-Peucker tolerance applied to every output geometry (topology preserved).
        MapTracker's 0.5 m moves a line by up to half a metre, GlobalMapNet's GAP threshold at its
        tightest: `resolution_preserving()` keeps what the metrics resolve.
    working_tolerance_m: light simplification applied to a piece after each stitch so its vertex
        count stays bounded over a long scene (far below `simplify_m`).
    close_ring_gap_m, min_ring_length_m: a boundary piece at least `min_ring_length_m` long whose
        start comes back within `close_ring_gap_m` of it after a stitch (or whose end does) is cut
        there and closed into a ring.
    ring_replace_covered: a closed boundary observation replaces an open piece when at least this
        fraction of the piece's buffer lies in the observation's buffer (otherwise it starts a piece).
    dedup_across_tracks: optional, off by default (MapTracker has none): drop a merged geometry
        whose `dedup_buffer_m` buffer is covered more than `dedup_covered` by the buffers of the
        longer (larger, for crossings) geometries of the same class already kept.
    """

    buffer_m: float = 1.0
    boundary_skip_covered: float = 0.95
    extend_covered_boundaries: bool = True
    crossing: str = "hull"
    min_crossing_area_m2: float = 2.0
    simplify_m: float = 0.5
    working_tolerance_m: float = 0.02
    close_ring_gap_m: float = 1.0
    min_ring_length_m: float = 10.0
    ring_replace_covered: float = 0.5
    dedup_across_tracks: bool = False
    dedup_buffer_m: float = 0.5
    dedup_covered: float = 0.9

    def __post_init__(self) -> None:
        if self.crossing not in CROSSING_MODES:
            raise ValueError(f"MergeConfig.crossing must be one of {CROSSING_MODES}, got {self.crossing!r}")
        positive = {"buffer_m": self.buffer_m, "dedup_buffer_m": self.dedup_buffer_m}
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"MergeConfig.{name} must be > 0, got {value}")
        non_negative = {
            "min_crossing_area_m2": self.min_crossing_area_m2, "simplify_m": self.simplify_m,
            "working_tolerance_m": self.working_tolerance_m, "close_ring_gap_m": self.close_ring_gap_m,
            "min_ring_length_m": self.min_ring_length_m,
        }
        for name, value in non_negative.items():
            if not value >= 0:
                raise ValueError(f"MergeConfig.{name} must be >= 0, got {value}")
        fractions = {
            "boundary_skip_covered": self.boundary_skip_covered, "ring_replace_covered": self.ring_replace_covered,
            "dedup_covered": self.dedup_covered,
        }
        for name, value in fractions.items():
            if not 0.0 < value <= 1.0:
                raise ValueError(f"MergeConfig.{name} must be in (0, 1], got {value}")

    @property
    def match_radius_m(self) -> float:
        """A vertex belongs to the overlap when its own buffer disc meets the other line's buffer."""
        return 2.0 * self.buffer_m

    @staticmethod
    def resolution_preserving() -> "MergeConfig":
        """MapTracker's rules without its losses at the metrics' resolution: crossings unioned, not
        hulled, and output simplified by `RESOLUTION_SIMPLIFY_M` instead of 0.5 m (the pipeline's
        default; `MergeConfig()` stays MapTracker's)."""
        return MergeConfig(crossing="union", simplify_m=RESOLUTION_SIMPLIFY_M)
