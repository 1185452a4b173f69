"""Ped-crossing merge: the convex hull of every point a track observed (MapTracker's rule)."""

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


def merge_crossing_track(observations: list[FloatArray], config: MergeConfig) -> shapely.Polygon | None:
    """Convex hull of all the track's points (global frame); None when it is under the area floor."""
    points = np.concatenate(observations, axis=0)
    hull = shapely.convex_hull(shapely.multipoints(points))
    if not isinstance(hull, shapely.Polygon) or hull.area < config.min_crossing_area_m2:
        return None
    polygon = shapely.Polygon(canonical_ring(hull))
    if config.simplify_m > 0:
        polygon = shapely.simplify(polygon, config.simplify_m, preserve_topology=True)
    if not isinstance(polygon, shapely.Polygon) or polygon.is_empty:
        return None
    return polygon
