"""Checks of the source map geometry at extraction: bad map data is refused, never silently changes GT.

Every element the GT is built from is checked when its map is read:

- a non-finite coordinate (NaN, infinity) anywhere: `DatasetError` naming the file, the element
  id and the field (with the vertex);
- a degenerate element: a line of fewer than 2 distinct points, a polygon of fewer than 3 distinct
  vertices or with all its vertices on one line: `DatasetError`;
- a self-intersecting polygon: `DatasetError`, except where the reference converter has a rule for
  it, which real maps need. There the rule is kept, so that our GT stays MapTracker's, and every
  use of it is a *repair* counted in the extract artifact's meta (`map_repairs`) and the report:

  | repair kind | what the reference does |
  |---|---|
  | `av2_drivable_area_invalid_dropped` | MapTracker drops a drivable area that is not a valid polygon |
  | `av2_lane_polygon_invalid_skipped` | MapTracker's divider rule skips a lane whose polygon (right boundary, reversed left boundary) is not valid |
  | `nuscenes_<layer>_polygon_invalid_dropped` | the nuScenes devkit (and MapTR / MapTracker) drop a polygon that is not valid (layers road_segment, lane, ped_crossing; degenerate ones too, as the devkit) |
  | `nuscenes_<layer>_line_degenerate_skipped` | the devkit skips a line of fewer than 2 nodes (road_divider, lane_divider) |

  A nuScenes repair counts for a scene when the element lies in one of the scene's map patches
  (the map covers a whole city); a line without any node touches no scene and is skipped
  uncounted, as the devkit does. An AV2 map covers one log, so its repairs count for that log.

Poses and calibration are checked by the readers themselves (`av2_log`, `nuscenes`).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import MultiPoint, Polygon
from shapely.geometry.base import BaseGeometry

from histrackmap.datasets.base import DatasetError

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
AV2_DRIVABLE_AREA_DROPPED = "av2_drivable_area_invalid_dropped"
AV2_LANE_POLYGON_SKIPPED = "av2_lane_polygon_invalid_skipped"


@dataclass(frozen=True)
class Where:
    """The file and scene a map element comes from (for the errors)."""

    path: Path | str
    scene_id: str | None = None

    def error(self, element: str, field_name: str, problem: str) -> DatasetError:
        return DatasetError(f"{element}: {problem}", path=self.path, scene_id=self.scene_id, field_name=field_name)


def check_finite(points: FloatArray, where: Where, element: str, field_name: str) -> FloatArray:
    """`points` (n, d) as float64; a non-finite coordinate is a `DatasetError` naming its vertex."""
    points = np.asarray(points, dtype=np.float64)
    bad = ~np.isfinite(points)
    if bad.any():
        vertex, axis = np.argwhere(bad)[0]
        name = "xyz"[axis] if points.ndim == 2 and points.shape[1] <= 3 else str(axis)
        raise where.error(element, field_name, f"non-finite coordinate {name} = {points[vertex, axis]} at vertex "
                                               f"{vertex} of {len(points)}")
    return points


def check_line(points: FloatArray, where: Where, element: str, field_name: str) -> FloatArray:
    """A finite line of at least 2 distinct points (x, y)."""
    points = check_finite(points, where, element, field_name)
    if len(_distinct_xy(points)) < 2:
        raise where.error(element, field_name, f"degenerate line: {len(points)} point(s), fewer than 2 distinct")
    return points


def check_polygon(points: FloatArray, where: Where, element: str, field_name: str) -> Polygon:
    """A finite, non-degenerate polygon ring (x, y[, z]); returned as a shapely Polygon, which may still
    be invalid (self-intersecting): the caller decides (`polygon_problem`)."""
    points = check_finite(points, where, element, field_name)
    distinct = _distinct_xy(points)
    if len(distinct) < 3:
        raise where.error(element, field_name, f"degenerate polygon: {len(distinct)} distinct vertices, fewer than 3")
    if MultiPoint(distinct).convex_hull.area == 0.0:
        raise where.error(element, field_name, f"degenerate polygon: its {len(distinct)} vertices lie on one line")
    return Polygon(points)


def polygon_problem(polygon: BaseGeometry) -> str | None:
    """None for a valid polygon, else shapely's reason (e.g. "Self-intersection[x y]")."""
    return None if polygon.is_valid else shapely.is_valid_reason(polygon)


def _distinct_xy(points: FloatArray) -> FloatArray:
    return np.unique(points[:, :2], axis=0) if len(points) else points[:, :2]


# ---- AV2 ---------------------------------------------------------------------------------------
def check_av2_map(static_map, where: Where) -> dict[str, int]:  # noqa: ANN001 - av2 ArgoverseStaticMap
    """Refuse bad geometry in an AV2 log map (`DatasetError`); returns the repairs MapTracker's rules
    will make to its drivable areas (the lane polygons are counted by `av2_lane_repairs`)."""
    repairs: Counter[str] = Counter()
    for area_id, area in static_map.vector_drivable_areas.items():
        element = f"drivable_areas[{area_id}]"
        polygon = check_polygon(np.asarray(area.xyz), where, element, "area_boundary")
        problem = polygon_problem(polygon)
        if problem is not None:
            log.warning("%s, scene %s: %s is not a valid polygon (%s): dropped, as MapTracker does",
                        where.path, where.scene_id, element, problem)
            repairs[AV2_DRIVABLE_AREA_DROPPED] += 1
    for crossing_id, crossing in static_map.vector_pedestrian_crossings.items():
        element = f"pedestrian_crossings[{crossing_id}]"
        edge1 = check_line(np.asarray(crossing.edge1.xyz), where, element, "edge1")
        edge2 = check_line(np.asarray(crossing.edge2.xyz), where, element, "edge2")
        problem = polygon_problem(check_polygon(np.concatenate([edge1, edge2[::-1]]), where, element, "edge1 + edge2"))
        if problem is not None:
            raise where.error(element, "edge1 + edge2", f"the crossing outline (edge1, then edge2 reversed) is not a "
                                                        f"valid polygon ({problem})")
    for lane_id, lane in static_map.vector_lane_segments.items():
        element = f"lane_segments[{lane_id}]"
        check_line(np.asarray(lane.left_lane_boundary.xyz), where, element, "left_lane_boundary")
        check_line(np.asarray(lane.right_lane_boundary.xyz), where, element, "right_lane_boundary")
    return dict(repairs)


def av2_lane_repairs(invalid_lane_ids: tuple[int, ...], where: Where) -> dict[str, int]:
    """Count (and log) the lanes MapTracker's divider rule skips for an invalid lane polygon."""
    for lane_id in invalid_lane_ids:
        log.warning("%s, scene %s: lane_segments[%d]: the lane polygon (right boundary, left boundary reversed) is "
                    "not valid: the lane is skipped for dividers, as MapTracker does", where.path, where.scene_id, lane_id)
    return {AV2_LANE_POLYGON_SKIPPED: len(invalid_lane_ids)} if invalid_lane_ids else {}


# ---- nuScenes ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DroppedElements:
    """Map elements a reader left out by the devkit's rules: (repair kind, token) and where they lie."""

    kinds: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    extents: tuple[BaseGeometry, ...] = ()  # where each element lies (global frame)
    _tree: shapely.STRtree | None = field(default=None, repr=False)

    @classmethod
    def of(cls, entries: list[tuple[str, str, BaseGeometry]]) -> "DroppedElements":
        if not entries:
            return cls()
        kinds, tokens, extents = zip(*entries)
        return cls(tuple(kinds), tuple(tokens), tuple(extents), shapely.STRtree(np.asarray(extents, dtype=object)))

    def touching(self, patch: BaseGeometry) -> set[tuple[str, str]]:
        """(kind, token) of the dropped elements whose extent meets `patch`."""
        if self._tree is None:
            return set()
        return {(self.kinds[i], self.tokens[i]) for i in self._tree.query(patch, predicate="intersects")}


def count_repairs(dropped: set[tuple[str, str]]) -> dict[str, int]:
    """Counts per repair kind of a set of (kind, token)."""
    return dict(sorted(Counter(kind for kind, _ in dropped).items()))


def merge_repairs(*parts: Mapping[str, int]) -> dict[str, int]:
    total: Counter[str] = Counter()
    for part in parts:
        total.update(part)
    return dict(sorted((k, v) for k, v in total.items() if v))


# ---- poses on the scene's own evidence -------------------------------------------------------------
# A pose file moved onto another street of the same map gives GT that looks right (the map is the
# city's) but is another street's. What does not move with the poses is the scene's own evidence of
# where it drove: nuScenes' box annotations (global frame, objects the LiDAR saw from the ego), and
# an AV2 log's own map (the area around that log's drive: its drivable area is where it drove).
ANNOTATION_REACH_M = 50.0
OFF_DRIVABLE_M = 2.0


def check_poses_near_annotations(ego_xy: FloatArray, annotations_xy: list[FloatArray], where: Where,
                                 field_name: str) -> None:
    """nuScenes: the ego drove where its scene's objects were annotated. Per keyframe with annotations
    (`annotations_xy[f]`, (n, 2) box centres, global frame), the distance from the ego to the nearest;
    a scene whose median of these exceeds `ANNOTATION_REACH_M` is refused (`DatasetError`): its poses
    lie elsewhere than its LiDAR saw. A scene without annotations (the synthetic data) is not checked."""
    nearest = [float(np.min(np.hypot(*(np.asarray(a, dtype=np.float64)[:, :2] - ego_xy[f]).T)))
               for f, a in enumerate(annotations_xy) if len(a)]
    if not nearest:
        return
    median = float(np.median(nearest))
    if median > ANNOTATION_REACH_M:
        far = sum(d > ANNOTATION_REACH_M for d in nearest)
        raise where.error("the poses", field_name,
                          f"the ego lies {median:.1f} m (median over {len(nearest)} annotated keyframes; {far} farther "
                          f"than {ANNOTATION_REACH_M:g} m) from the nearest object annotated at its keyframe: the poses "
                          "do not drive where the scene's LiDAR saw its objects (a pose file moved onto another "
                          "street?)")


def check_poses_on_drivable_area(ego_xy: FloatArray, drivable: list[BaseGeometry], where: Where,
                                 field_name: str) -> None:
    """AV2: a log's map covers that log's drive, so its keyframes lie on its drivable area. A log with
    more than half of its keyframes farther than `OFF_DRIVABLE_M` from it is refused (`DatasetError`)."""
    if not len(ego_xy) or not drivable:
        return
    surface = shapely.union_all(np.array([shapely.make_valid(p) for p in drivable], dtype=object))
    distance = shapely.distance(surface, shapely.points(np.asarray(ego_xy, dtype=np.float64)[:, :2]))
    off = int(np.count_nonzero(distance > OFF_DRIVABLE_M))
    if off > len(ego_xy) / 2:
        raise where.error("the poses", field_name,
                          f"{off} of {len(ego_xy)} keyframes lie off the log map's drivable area (more than "
                          f"{OFF_DRIVABLE_M:g} m, up to {float(distance.max()):.1f} m): the poses do not drive where "
                          "the log's own map is (a pose file moved onto another street, or of another log?)")
