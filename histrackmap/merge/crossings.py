"""Ped-crossing merge: the convex hull of every point a track observed (MapTracker's rule), or the
union of the observed polygons (`MergeConfig.crossing="union"`)."""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.merge.config import MergeConfig

FloatArray = NDArray[np.float64]


def canonical_ring(polygon: shapely.Polygon) -> FloatArray:
    """Exterior ring, counter-clockwise, starting at the vertex farthest from the centroid.

    GEOS starts a hull's ring wherever its algorithm happens to, which depends on the frame; the
    simplification that follows keeps the ring's first vertex, so the start is chosen from the
    shape itself. Returns (n + 1, 2), first vertex repeated last.
    """
    ring = shapely.get_coordinates(polygon.exterior)[:-1]
    signed_area2 = np.sum(ring[:, 0] * np.roll(ring[:, 1], -1) - np.roll(ring[:, 0], -1) * ring[:, 1])
    if signed_area2 < 0:
        ring = ring[::-1]
    centroid = shapely.get_coordinates(shapely.centroid(polygon))[0]
    start = int(np.argmax(np.linalg.norm(ring - centroid, axis=1)))
    ring = np.roll(ring, -start, axis=0)
    return np.concatenate([ring, ring[:1]])


GRID_M = 1e-4  # the union's precision grid: GEOS leaves no slivers between observations that share an edge


def observed_union(observations: list[FloatArray]) -> shapely.Geometry:
    """The largest part of the union of the observations taken as polygons (each made valid: a
    self-crossing prediction keeps its area); an empty Polygon when none has area."""
    polygons = [shapely.make_valid(shapely.Polygon(ring)) for ring in observations if len(ring) >= 3]
    parts = [p for g in polygons for p in shapely.get_parts(g) if p.geom_type == "Polygon" and p.area > 0]
    if not parts:
        return shapely.Polygon()
    union = shapely.union_all(np.array(parts, dtype=object), grid_size=GRID_M)
    largest = max((p for p in shapely.get_parts(union) if p.geom_type == "Polygon"), key=lambda p: p.area,
                  default=shapely.Polygon())
    return shapely.Polygon(largest.exterior) if not largest.is_empty else largest


def merge_crossing_track(observations: list[FloatArray], config: MergeConfig) -> shapely.Polygon | None:
    """The track's crossing (global frame): convex hull of all its points ("hull") or the union of
    its observed polygons ("union"); None when it is under the area floor."""
    if config.crossing == "union":
        shape = observed_union(observations)
    else:
        shape = shapely.convex_hull(shapely.multipoints(np.concatenate(observations, axis=0)))
    if not isinstance(shape, shapely.Polygon) or shape.is_empty or shape.area < config.min_crossing_area_m2:
        return None
    polygon = shapely.Polygon(canonical_ring(shape))
    if config.simplify_m > 0:
        polygon = shapely.simplify(polygon, config.simplify_m, preserve_topology=True)
    if not isinstance(polygon, shapely.Polygon) or polygon.is_empty:
        return None
    return polygon
