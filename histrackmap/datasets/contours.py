"""Polygon contours cut by the ROI: road boundaries and pedestrian-crossing outlines.

Shared by the AV2 and nuScenes extractors (MapTracker's conventions, docs/data.md):

- **Boundaries**: every exterior ring of the drivable area is made clockwise and every hole
  counter-clockwise (the drivable side is on the right of the line), each ring is cut by the ROI
  shrunk by `BOUNDARY_MARGIN_M` (0.2 m: no spurious boundary along the ROI edge), and the pieces
  of one ring are line-merged. `boundary_contours`.
- **Pedestrian crossings**: the exterior ring is made counter-clockwise, cut by the exact ROI, the
  pieces line-merged (still several: concatenated in order) and closed (first point repeated
  last); a contour of fewer than 3 points or enclosing under `min_area_m2` (1 m²) is dropped.
  `ped_crossing_contour`.

**Crossings at an ROI corner** (docs/data.md's "cut by the exact ROI, pieces line-merged and closed",
taken literally, as MapTracker does). The cut keeps the parts of the ring inside the *closed* ROI;
every run of the ring outside it is replaced by the straight chord from where the ring leaves to
where it comes back (the pieces, line-merged and concatenated in order, then closed). A crossing
clipped to the patch has edges along the ROI edges, but only up to rounding: after the move into
the LiDAR frame (nuScenes) those vertices lie some 1e-13 m inside or outside the ROI edge. So:
an edge a hair inside is kept; one a hair outside is cut, and the chord that replaces it runs
along it, so one such edge costs nothing; when both edges at the corner lie outside, the chord
joins their far ends and the corner is gone (a square becomes a triangle); an edge tilted across
the ROI edge by rounding is cut where it crosses it, and the chord cuts off part of the corner.
Which case a crossing falls in is decided by the last bits of the pose and of the transform,
hence `nuscenes_map` repeats MapTracker's and the devkit's floating-point operations exactly
(`patch_angle_deg`, `to_patch_frame`); nothing here rounds or snaps to the ROI.

All inputs are shapely geometries already in the local frame (x forward, y left, metres); 2-D or
3-D coordinates both work (z is carried, never used). Outputs are `LineString`s in the same frame.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import shapely
from shapely import ops
from shapely.geometry import LinearRing, LineString, MultiLineString, Polygon, box
from shapely.geometry.base import BaseGeometry

from histrackmap.types import Roi

BOUNDARY_MARGIN_M = 0.2
"""Boundaries are cut by the ROI shrunk by this much on every side (MapTracker)."""

PED_CROSSING_MIN_AREA_M2 = 1.0
"""Pedestrian-crossing contours enclosing less than this are dropped (MapTracker, AV2)."""

_CLOSED_ATOL_M = 1e-3  # a contour whose ends are this close already counts as closed


def roi_box(roi: Roi, margin_m: float = 0.0) -> Polygon:
    """The ROI rectangle centred on the local origin, shrunk by `margin_m` on every side."""
    if not (0.0 <= margin_m < min(roi.half_x_m, roi.half_y_m)):
        raise ValueError(f"margin {margin_m} m does not fit the ROI {roi.name}")
    return box(-roi.half_x_m + margin_m, -roi.half_y_m + margin_m, roi.half_x_m - margin_m, roi.half_y_m - margin_m)


def polygons_of(area: BaseGeometry | Iterable[BaseGeometry]) -> list[Polygon]:
    """The non-empty polygons of a Polygon, MultiPolygon, GeometryCollection or a list of them, in order."""
    if isinstance(area, BaseGeometry):
        area = [area]
    parts = shapely.get_parts(np.asarray(list(area), dtype=object)) if area else []
    out: list[Polygon] = []
    for part in parts:
        if isinstance(part, Polygon):
            if not part.is_empty:
                out.append(part)
        elif part.geom_type in ("MultiPolygon", "GeometryCollection"):
            out.extend(polygons_of(part))
    return out


def oriented_rings(area: BaseGeometry | Iterable[BaseGeometry]) -> list[LinearRing]:
    """All exterior rings made clockwise (in polygon order), then all holes made counter-clockwise."""
    polygons = polygons_of(area)
    exteriors = [_oriented(p.exterior, ccw=False) for p in polygons]
    holes = [_oriented(ring, ccw=True) for p in polygons for ring in p.interiors]
    return exteriors + holes


def cut_ring(ring: LinearRing | LineString, clip: Polygon) -> list[LineString]:
    """The parts of `ring` inside `clip`, the pieces of one ring line-merged; isolated touch points dropped.

    A ring lying wholly inside comes back as one closed `LineString` starting at the ring's first
    vertex. Lines are returned in shapely's order (`linemerge` of the clipped pieces).
    """
    pieces = ring.intersection(clip)
    lines = line_parts(pieces)
    if len(lines) > 1 or isinstance(pieces, MultiLineString):
        lines = line_parts(ops.linemerge(lines))
    return [line for line in lines if line.length > 0.0]


def boundary_contours(area: BaseGeometry | Iterable[BaseGeometry], roi: Roi,
                      margin_m: float = BOUNDARY_MARGIN_M) -> list[LineString]:
    """Road boundaries of a drivable area already unioned and in the local frame.

    `area`: the union of the drivable polygons (Polygon / MultiPolygon / GeometryCollection, or
    a list of them). Exterior rings clockwise first (in polygon order), then holes
    counter-clockwise, each cut by the ROI shrunk by `margin_m` and line-merged.
    """
    clip = roi_box(roi, margin_m)
    return [line for ring in oriented_rings(area) for line in cut_ring(ring, clip)]


def ped_crossing_contour(polygon: Polygon, roi: Roi, *,
                         min_area_m2: float = PED_CROSSING_MIN_AREA_M2) -> LineString | None:
    """Closed outline of one pedestrian crossing inside the exact ROI, or None.

    The exterior is made counter-clockwise and cut by the ROI; the pieces are line-merged and, if
    still several, concatenated in order; the line is closed by repeating its first point unless
    its ends already agree within 1 mm. None when nothing is inside, when the contour has fewer
    than 3 points, or when it encloses less than `min_area_m2`.
    """
    if polygon.is_empty:
        return None
    ring = _oriented(polygon.exterior, ccw=True)
    pieces = ring.intersection(roi_box(roi))
    if isinstance(pieces, LineString):
        line = pieces
    else:
        parts = line_parts(pieces)
        if not parts:
            return None
        merged = ops.linemerge(parts)
        if isinstance(merged, LineString):
            line = merged
        else:
            line = LineString(np.concatenate([np.asarray(p.coords) for p in merged.geoms], axis=0))
    if line.is_empty:
        return None
    coords = np.asarray(line.coords)
    if not np.allclose(coords[0], coords[-1], atol=_CLOSED_ATOL_M):
        coords = np.concatenate([coords, coords[:1]], axis=0)
        line = LineString(coords)
    if len(coords) < 3 or Polygon(coords).area < min_area_m2:
        return None
    return line


def _oriented(ring: LinearRing, *, ccw: bool) -> LinearRing:
    return ring if ring.is_ccw == ccw else LinearRing(np.asarray(ring.coords)[::-1])


def line_parts(geometry: BaseGeometry) -> list[LineString]:
    """The non-empty LineStrings of a (multi)line or collection, in order; points dropped."""
    if geometry.is_empty:
        return []
    if isinstance(geometry, LineString):
        return [geometry]
    out: list[LineString] = []
    for part in getattr(geometry, "geoms", ()):
        out.extend(line_parts(part))
    return out
