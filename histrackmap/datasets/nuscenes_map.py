"""Per-keyframe vector GT from a `NuScenesMap`, by MapTracker's conventions (docs/data.md).

The map is queried at the LIDAR_TOP pose: a patch `roi.x_extent` long along the LiDAR's forward
(y) axis and `roi.y_extent` wide along its x axis, rotated by the LiDAR yaw
(`NuScenesMapExplorer.get_patch_coord`). Geometry is clipped to the patch in the global frame,
moved into the LiDAR's planar frame (x right, y forward), built there, and finally rotated by
-90 deg into the local frame (x forward, y left). The yaw and the move repeat MapTracker's and
the devkit's floating-point operations exactly (`patch_angle_deg`, `to_patch_frame`): crossings
cut by an ROI corner depend on their last bits (`contours.ped_crossing_contour`).

- divider: `road_divider` then `lane_divider` lines clipped to the patch, one instance per part;
  no merging.
- ped_crossing: clipped crossing polygons merged largest first (`merge_ped_crossings`), small ones
  filtered, outlines closed (`contours.ped_crossing_contour`, exact ROI).
- boundary: union of the clipped `road_segment` polygons, union of the clipped `lane` polygons,
  union of both; rings as AV2 (`contours.boundary_contours`, ROI shrunk by 0.2 m).

`LocationLayers` holds one location's shapely geometry and STR-trees, built once per map. Building
it checks the records (`histrackmap.datasets.validate`): a non-finite node coordinate is a
`DatasetError`; the devkit's skips (invalid polygons, lines of fewer than 2 nodes) are kept and
recorded in `LocationLayers.dropped`, so that each scene counts the ones its patches meet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer
from numpy.typing import NDArray
from pyquaternion import Quaternion
from shapely import affinity
from shapely.geometry import LineString, MultiPoint, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.ops import unary_union

from histrackmap.datasets.contours import boundary_contours, line_parts, ped_crossing_contour, polygons_of
from histrackmap.datasets.validate import DroppedElements, Where, polygon_problem
from histrackmap.geometry import exact
from histrackmap.types import MapClass, Roi

PARALLEL_TOLERANCE = 0.01  # 1 - |cos| of the rectangles' long axes (about 8 deg)
SMALL_PARALLEL_TOLERANCE = 0.001
HULL_FILL_RATIO = 0.8  # area(union) / area(convex hull) needed to merge
MIN_AREA_M2 = 1.0
COVERED_MAX_AREA_M2 = 20.0


@dataclass(frozen=True, eq=False)
class _Layer:
    geometries: NDArray[np.object_]
    tree: shapely.STRtree

    @classmethod
    def of(cls, geometries: list[BaseGeometry]) -> "_Layer":
        array = np.empty(len(geometries), dtype=object)
        array[:] = geometries
        return cls(array, shapely.STRtree(array))

    def clipped(self, patch: Polygon) -> list[BaseGeometry]:
        """Non-empty intersections with `patch`, in record order."""
        if len(self.geometries) == 0:
            return []
        hits = np.sort(self.tree.query(patch, predicate="intersects"))
        if len(hits) == 0:
            return []
        clipped = shapely.intersection(self.geometries[hits], patch)
        return [g for g in clipped if not g.is_empty]


@dataclass(frozen=True, eq=False)
class LocationLayers:
    """One location's layers as shapely geometry (invalid polygons and lines of fewer than 2 nodes
    skipped, as the devkit; `dropped` says which and where)."""

    road_dividers: _Layer
    lane_dividers: _Layer
    ped_crossings: _Layer
    road_segments: _Layer
    lanes: _Layer
    dropped: DroppedElements = DroppedElements()

    @classmethod
    def from_map(cls, nusc_map: NuScenesMap, where: Where | None = None) -> "LocationLayers":
        """`where`: the expansion file, named in the `DatasetError` of a non-finite node coordinate."""
        where = where or Where(f"maps/expansion/{nusc_map.map_name}.json")
        nodes = {node["token"]: (node["x"], node["y"]) for node in nusc_map.node}
        dropped: list[tuple[str, str, BaseGeometry]] = []

        def coords(tokens: list[str], layer: str, record: dict, field_name: str) -> NDArray[np.float64]:
            xy = np.asarray([nodes[t] for t in tokens], dtype=np.float64).reshape(-1, 2)
            bad = np.flatnonzero(~np.isfinite(xy).all(axis=1))
            if len(bad):
                node = tokens[int(bad[0])]
                raise where.error(f"{layer} {record['token']}", f"{field_name} -> node {node} x, y",
                                  f"non-finite node coordinate {nodes[node]}")
            return xy

        def line(layer: str, record: dict) -> LineString | None:
            tokens = nusc_map.get("line", record["line_token"])["node_tokens"]
            xy = coords(tokens, layer, record, "line.node_tokens")
            if len(xy) >= 2:
                return LineString(xy)
            if len(xy):  # a line without nodes lies nowhere: skipped uncounted, as the devkit
                dropped.append((f"nuscenes_{layer}_line_degenerate_skipped", record["token"], MultiPoint(xy)))
            return None

        def polygon(layer: str, record: dict) -> Polygon | None:
            polygon_record = nusc_map.get("polygon", record["polygon_token"])
            exterior = coords(polygon_record["exterior_node_tokens"], layer, record, "polygon.exterior_node_tokens")
            holes = [coords(hole["node_tokens"], layer, record, "polygon.holes") for hole in polygon_record["holes"]]
            shape = Polygon(exterior, [h for h in holes if len(h)]) if len(exterior) else Polygon()
            if not shape.is_empty and polygon_problem(shape) is None:
                return shape
            if len(exterior):  # where it lies: the region its outline encloses, made valid
                extent = shapely.make_valid(shape) if not shape.is_empty else MultiPoint(exterior)
                dropped.append((f"nuscenes_{layer}_polygon_invalid_dropped", record["token"],
                                extent if not extent.is_empty else MultiPoint(exterior)))
            return None

        def lines(layer: str) -> _Layer:
            return _Layer.of([g for g in (line(layer, r) for r in getattr(nusc_map, layer)) if g is not None])

        def polygons(layer: str) -> _Layer:
            return _Layer.of([g for g in (polygon(layer, r) for r in getattr(nusc_map, layer)) if g is not None])

        return cls(lines("road_divider"), lines("lane_divider"), polygons("ped_crossing"),
                   polygons("road_segment"), polygons("lane"), DroppedElements.of(dropped))


def frame_patch(lidar_xy: tuple[float, float], angle_deg: float, roi: Roi) -> Polygon:
    """The keyframe's map patch (global frame): `roi.x_extent` along the LiDAR's forward (y) axis, at the
    patch angle `angle_deg` (`patch_angle_deg`)."""
    return NuScenesMapExplorer.get_patch_coord((lidar_xy[0], lidar_xy[1], roi.x_extent_m, roi.y_extent_m), angle_deg)


def patch_angle_deg(global_SE3_lidar: NDArray[np.float64]) -> float:
    """The patch angle MapTracker queries the map with: the LiDAR's yaw in degrees.

    Computed its way, bit for bit (the last bits decide which ROI-corner crossings keep the
    corner, see `to_patch_frame`): the 4x4 turned into a quaternion (pyquaternion), the devkit's
    `quaternion_yaw` of it, then `yaw / pi * 180`.
    """
    q = Quaternion(matrix=np.asarray(global_SE3_lidar, dtype=np.float64)).q  # its checks and its trace method
    heading = exact.matmul_fma(exact.quaternion_matrix(q), np.array([1.0, 0.0, 0.0]))  # `quaternion_yaw`, without BLAS
    return float(np.arctan2(heading[1], heading[0]) / np.pi * 180)


def to_patch_frame(geometry: BaseGeometry, center_xy: tuple[float, float], angle_deg: float) -> BaseGeometry:
    """Global -> the patch's frame, by the devkit's own arithmetic (`NuScenesMapExplorer._get_layer_polygon`).

    `affinity.rotate` by -angle degrees about the centre, then `affinity.affine_transform` moving
    the centre to the origin. A vertex the patch clip put on the patch edge lands within about
    1e-13 m of the ROI edge, inside or outside it; the crossing contour's cut by the exact ROI
    keeps or drops the edges lying there on that sign, so only the same floating-point operations
    on the same inputs reproduce MapTracker's crossings at ROI corners.
    """
    x, y = center_xy
    rotated = affinity.rotate(geometry, -angle_deg, origin=(x, y), use_radians=False)
    return affinity.affine_transform(rotated, [1.0, 0.0, 0.0, 1.0, -x, -y])


def _patch_to_local(coords: NDArray[np.float64]) -> NDArray[np.float64]:
    """LiDAR planar frame (x right, y forward) -> local frame (x forward, y left): rotate by -90 deg."""
    coords = np.asarray(coords, dtype=np.float64)[:, :2]
    return np.stack([coords[:, 1], -coords[:, 0]], axis=1)


def _long_axis(geometry: BaseGeometry) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two consecutive edges of the minimum rotated rectangle and their lengths (zeros if degenerate)."""
    rect = geometry.minimum_rotated_rectangle
    if not isinstance(rect, Polygon):
        return np.zeros((2, 2)), np.zeros(2)
    corners = np.asarray(rect.exterior.coords)[:3, :2]
    edges = corners[1:] - corners[:-1]
    return edges, np.linalg.norm(edges, axis=1)


def _cos(u: NDArray[np.float64], nu: float, v: NDArray[np.float64], nv: float) -> float:
    with np.errstate(invalid="ignore", divide="ignore"):
        return float(exact.dot(u, v) / (nu * nv))


def _hull_ratio(union: BaseGeometry) -> float:
    hull_area = union.convex_hull.area
    return union.area / hull_area if hull_area > 0 else 0.0


def _merge_parallel(polygons: list[Polygon]) -> list[BaseGeometry]:
    """First pass: largest first, absorb overlapping-envelope crossings with parallel long axes."""
    polygons = sorted(polygons, key=lambda p: p.area, reverse=True)
    tree = shapely.STRtree(polygons)
    remaining = set(range(len(polygons)))
    axes: dict[int, tuple[NDArray[np.float64], float]] = {}  # the rectangle is costly: computed when needed

    def long_axis(k: int) -> tuple[NDArray[np.float64], float]:
        if k not in axes:
            edges, lengths = _long_axis(polygons[k])
            axes[k] = (edges[lengths.argmax()], float(lengths.max()))
        return axes[k]

    merged: list[BaseGeometry] = []
    for i, leader in enumerate(polygons):
        if i not in remaining:
            continue
        remaining.discard(i)
        merged.append(leader)
        for j in sorted(tree.query(leader), key=lambda k: polygons[k].area, reverse=True):
            if j not in remaining:
                continue
            (axis, axis_len), (other_axis, other_len) = long_axis(i), long_axis(j)
            cos = _cos(axis, axis_len, other_axis, other_len)
            if 1.0 - abs(cos) < PARALLEL_TOLERANCE and _hull_ratio(polygons[j].union(leader)) > HULL_FILL_RATIO:
                merged[-1] = merged[-1].union(polygons[j])
                remaining.discard(j)
    return merged


def _merge_small(geometries: list[BaseGeometry]) -> list[BaseGeometry]:
    """Second pass: absorb smaller overlapping pieces when the union keeps the leader's rectangle axes."""
    tree = shapely.STRtree(geometries)
    remaining = set(range(len(geometries)))
    merged: list[BaseGeometry] = []
    for i, leader in enumerate(geometries):
        if i not in remaining:
            continue
        remaining.discard(i)
        merged.append(leader)
        edges = lengths = None
        for j in sorted(tree.query(leader), key=lambda k: geometries[k].area, reverse=True):
            other = geometries[j]
            if j not in remaining or other.area >= leader.area:
                continue
            if edges is None:
                edges, lengths = _long_axis(leader)
            union = other.union(leader)
            union_edges, union_lengths = _long_axis(union)
            parallel = sum(1.0 - abs(_cos(edges[a], lengths[a], union_edges[b], union_lengths[b])) < SMALL_PARALLEL_TOLERANCE
                           for a in (0, 1) for b in (0, 1))
            if parallel == 2 and _hull_ratio(union) > HULL_FILL_RATIO:
                merged[-1] = merged[-1].union(other)
                remaining.discard(j)
    return merged


def merge_ped_crossings(polygons: list[Polygon]) -> list[Polygon]:
    """MapTracker's crossing clean-up: merge pieces, split, drop < 1 m² and 1-20 m² covered by another."""
    if not polygons:
        return []
    pieces = [p for g in _merge_small(_merge_parallel(polygons)) for p in polygons_of(g) if p.is_valid]
    kept = []
    for i, piece in enumerate(pieces):
        area = piece.area
        if area < MIN_AREA_M2:
            continue
        if area < COVERED_MAX_AREA_M2 and any(j != i and piece.covered_by(other) for j, other in enumerate(pieces)):
            continue
        kept.append(piece)
    return kept


def extract_frame(layers: LocationLayers, lidar_xy: tuple[float, float], angle_deg: float,
                  roi: Roi) -> list[tuple[MapClass, NDArray[np.float64]]]:
    """GT instances of one keyframe: (class, (N, 2) local-frame points), ped crossings, dividers, boundaries.

    `lidar_xy`: the LiDAR's global x, y; `angle_deg`: its yaw in degrees (`patch_angle_deg`).
    """
    patch = frame_patch(lidar_xy, angle_deg, roi)
    lidar_roi = Roi(roi.y_extent_m, roi.x_extent_m)  # the ROI in the LiDAR frame (x right, y forward)

    def to_patch(geometry: BaseGeometry) -> BaseGeometry:
        return to_patch_frame(geometry, lidar_xy, angle_deg)

    out: list[tuple[MapClass, NDArray[np.float64]]] = []
    crossings = [p for g in layers.ped_crossings.clipped(patch) for p in polygons_of(to_patch(g)) if p.is_valid]
    for polygon in merge_ped_crossings(crossings):
        contour = ped_crossing_contour(polygon, lidar_roi, min_area_m2=0.0)
        if contour is not None:
            out.append((MapClass.PED_CROSSING, _patch_to_local(np.asarray(contour.coords))))

    for layer in (layers.road_dividers, layers.lane_dividers):
        for clipped in layer.clipped(patch):
            for part in line_parts(to_patch(clipped)):
                out.append((MapClass.DIVIDER, _patch_to_local(np.asarray(part.coords))))

    roads = unary_union([to_patch(g) for g in layers.road_segments.clipped(patch)])
    lanes = unary_union([to_patch(g) for g in layers.lanes.clipped(patch)])
    area = unary_union([roads, lanes])
    for line in boundary_contours(area, lidar_roi):
        out.append((MapClass.BOUNDARY, _patch_to_local(np.asarray(line.coords))))
    return out
