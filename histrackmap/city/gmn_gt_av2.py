"""GlobalMapNet's AV2 ground truth: a log's map as its `argo_gt_map.py` builds it.

From the log's `ArgoverseStaticMap` (facts read from Honminden/GlobalMapNet):
- divider: each lane segment's right, then left lane boundary (3-D) whose mark type is not NONE or
  UNKNOWN, in the map's lane order; one is dropped when its 0.3 m buffer meets a kept one's in
  more than 0.2 x the shorter length (m^2, its rule as written); then dropped when it overlaps a
  boundary by the same rule; then joined end to end (`join_dividers`).
- ped_crossing: edge1 followed by edge2 reversed, as a polygon; its exterior counter-clockwise.
- boundary: the rings of the union of the drivable areas, exteriors clockwise, holes
  counter-clockwise.
- Order: boundaries, dividers, crossings as built (no sorting); coordinates cut to x, y.
GlobalMapNet keys AV2 GT by log: a scene is scored on its own log's map. A city (several logs) is
scored here on the same builder run over the union of its logs' records (`Av2Sources.union`:
lane segments and crossings by id, every drivable area), a choice of ours: GlobalMapNet has no
AV2 city protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.city.gmn_gt import GmnMap, area_contours, oriented_line, ordered_map, polygon_parts
from histrackmap.datasets.av2_map import join_ends
from histrackmap.types import MapClass

FloatArray = NDArray[np.float64]
OVERLAP_BUFFER_M = 0.3
OVERLAP_FRACTION = 0.2
JOIN_EPS_M = 0.1
NO_MARK = ("NONE", "UNKNOWN")


@dataclass(frozen=True, eq=False)
class Av2Sources:
    """The records of one or more log maps the builder reads: (id, (N, 3) xyz) each.

    `dividers`: marked lane boundaries as (lane segment id * 2 + side) with side 0 right, 1 left,
    in the map's order; `crossings`: polygon vertices; `drivable`: drivable-area rings."""

    dividers: tuple[tuple[int, FloatArray], ...]
    crossings: tuple[tuple[int, FloatArray], ...]
    drivable: tuple[tuple[int, FloatArray], ...]

    @classmethod
    def from_log_map(cls, path: Path | str) -> "Av2Sources":
        from av2.map.map_api import ArgoverseStaticMap

        static_map = ArgoverseStaticMap.from_json(Path(path))
        dividers = []
        for lane_id, lane in static_map.vector_lane_segments.items():
            for side, (boundary, mark) in enumerate(((lane.right_lane_boundary, lane.right_mark_type),
                                                     (lane.left_lane_boundary, lane.left_mark_type))):
                if mark not in NO_MARK and len(boundary.xyz) >= 2:
                    dividers.append((int(lane_id) * 2 + side, np.asarray(boundary.xyz, dtype=np.float64)))
        crossings = [(int(k), np.concatenate([c.edge1.xyz, c.edge2.xyz[::-1]]).astype(np.float64))
                     for k, c in static_map.vector_pedestrian_crossings.items()]
        drivable = [(int(k), np.asarray(d.xyz, dtype=np.float64)) for k, d in static_map.vector_drivable_areas.items()]
        return cls(tuple(dividers), tuple(crossings), tuple(drivable))

    @staticmethod
    def union(parts: list["Av2Sources"]) -> "Av2Sources":
        """Several logs' records: lane boundaries and crossings once per id (the first log's), in the
        order first met; every drivable area (logs crop them differently; the builder unions them)."""
        def once(records: list[tuple[int, FloatArray]]) -> tuple[tuple[int, FloatArray], ...]:
            seen: dict[int, FloatArray] = {}
            for key, xyz in records:
                seen.setdefault(key, xyz)
            return tuple(seen.items())

        return Av2Sources(once([r for p in parts for r in p.dividers]), once([r for p in parts for r in p.crossings]),
                          tuple(r for p in parts for r in p.drivable))


def _overlaps(a: shapely.Geometry, b: shapely.Geometry, a_buffer: shapely.Geometry, b_buffer: shapely.Geometry) -> bool:
    shorter = min(a.length, b.length)
    return float(shapely.area(shapely.intersection(a_buffer, b_buffer))) > OVERLAP_FRACTION * shorter


def drop_repeated(lines: list[shapely.LineString]) -> list[shapely.LineString]:
    """A divider listed by both its lanes is kept once (the first)."""
    buffers = shapely.buffer(np.array(lines, dtype=object), OVERLAP_BUFFER_M) if lines else []
    kept: list[int] = []
    for i, line in enumerate(lines):
        if not any(_overlaps(line, lines[k], buffers[i], buffers[k]) for k in kept):
            kept.append(i)
    return [lines[k] for k in kept]


def drop_on_boundaries(dividers: list[shapely.LineString], boundaries: list[shapely.LineString]
                       ) -> list[shapely.LineString]:
    """Dividers that run along a boundary are dropped."""
    if not dividers or not boundaries:
        return list(dividers)
    divider_buffers = shapely.buffer(np.array(dividers, dtype=object), OVERLAP_BUFFER_M)
    boundary_buffers = shapely.buffer(np.array(boundaries, dtype=object), OVERLAP_BUFFER_M)
    return [d for i, d in enumerate(dividers)
            if not any(_overlaps(d, b, divider_buffers[i], boundary_buffers[k]) for k, b in enumerate(boundaries))]


def join_dividers(lines: list[FloatArray]) -> list[FloatArray]:
    """Pieces meeting end to end (3-D end distance < `JOIN_EPS_M`) joined, the first line growing
    for as long as some later one meets it: the first of the later lines that does, and of its
    pairings the first in the order start-start, start-end, end-start, end-end (both meeting
    vertices kept); a line nothing meets is done."""
    return join_ends([np.asarray(line) for line in lines], JOIN_EPS_M)  # MapTracker's connect_lines, the same walk


def av2_gmn_map(sources: Av2Sources) -> GmnMap:
    """The GT map of the logs' records as GlobalMapNet's `gen_argo_gt_map` builds one log's."""
    dividers = [shapely.LineString(xyz) for _, xyz in sources.dividers]
    dividers = drop_repeated([d for d in dividers if not d.is_empty and d.is_valid])
    crossings = [oriented_line(shapely.Polygon(xyz).exterior, ccw=True) for _, xyz in sources.crossings]
    # an invalid drivable area (a self-intersecting ring) is dropped, as MapTracker's extractor and
    # ours drop it (`av2_drivable_area_invalid_dropped`): GEOS cannot union it
    valid_areas = [area for area in (shapely.Polygon(xyz) for _, xyz in sources.drivable) if area.is_valid]
    areas = shapely.union_all(np.array(valid_areas, dtype=object)) if valid_areas else shapely.Polygon()
    boundaries = area_contours(polygon_parts(areas))
    dividers = drop_on_boundaries(dividers, boundaries)
    joined = [shapely.LineString(xyz) for xyz in join_dividers([shapely.get_coordinates(d, include_z=True)
                                                                 for d in dividers])]
    by_class = {int(MapClass.BOUNDARY): boundaries, int(MapClass.DIVIDER): joined,
                int(MapClass.PED_CROSSING): [c for c in crossings if not c.is_empty]}
    return ordered_map(by_class, sort_by_centroid=False)
