"""Ground-truth map elements of one AV2 log map, queried per keyframe (docs/data.md, MapTracker's rule).

`Av2LogMap.from_static_map` prepares everything that does not change between the frames of a log
(lane graph, drivable-area polygons, crossing outlines, spatial indexes). `Av2LogMap.extract` then
builds one keyframe's elements in the ego frame at that keyframe, in the order MapTracker does:

- ped crossings: edge1 + reversed edge2 moved to the ego frame, contour cut by the exact ROI
  (`contours.ped_crossing_contour`);
- boundaries: valid drivable areas clipped to the patch (ROI-sized box at the ego pose, city
  frame), moved to the ego frame, unioned, contours cut by the ROI shrunk by 0.2 m
  (`contours.boundary_contours`);
- dividers: the lane graph's paths (`av2_dividers`), clipped to the patch, moved to the ego
  frame, deduplicated, joined end to end, and those lying on a boundary dropped.

Geometry is carried in 3-D through the steps where MapTracker does (the clipped divider end points
take their height from the city-frame clip); the returned arrays are 2-D.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely import affinity
from shapely.geometry import MultiPolygon, Polygon, box
from shapely.geometry.base import BaseGeometry
from shapely.strtree import STRtree

from histrackmap.datasets import contours
from histrackmap.datasets.av2_dividers import (
    JOIN_ENDS_M, LOCAL_DUPLICATE_BUFFER_M, LOCAL_DUPLICATE_IOU, ON_BOUNDARY_AREA_PER_M, ON_BOUNDARY_BUFFER_M,
    LaneGraph, LaneRecord,
)
from histrackmap.geometry import exact
from histrackmap.geometry.se3 import yaw_of
from histrackmap.types import Roi

FloatArray = NDArray[np.float64]
_CITY_FILTER_MARGIN_M = 5.0


@dataclass(frozen=True)
class FrameElements:
    """One keyframe's map elements, each an (n, 2) array in the ego frame (metres)."""

    ped_crossings: tuple[FloatArray, ...]
    dividers: tuple[FloatArray, ...]
    boundaries: tuple[FloatArray, ...]


class Av2LogMap:
    """An AV2 log's vector map, prepared once for per-keyframe extraction."""

    def __init__(self, lanes: list[LaneRecord], drivable_xyz: list[FloatArray],
                 crossings_xyz: list[FloatArray]):
        self.lane_graph = LaneGraph(lanes)
        areas = np.asarray([Polygon(xyz) for xyz in drivable_xyz], dtype=object)
        # MapTracker's rule: invalid drivable areas are dropped (counted by validate.check_av2_map)
        self._areas = areas[shapely.is_valid(areas)] if len(areas) else areas
        self._area_tree = STRtree(self._areas)
        self._crossings_xyz = crossings_xyz  # edge1 + reversed edge2, city frame
        self._crossing_bounds = (np.array([np.r_[xyz[:, :2].min(0), xyz[:, :2].max(0)] for xyz in crossings_xyz])
                                 if crossings_xyz else np.zeros((0, 4)))

    @classmethod
    def from_static_map(cls, static_map) -> "Av2LogMap":  # noqa: ANN001 - av2 ArgoverseStaticMap
        lanes = [LaneRecord.from_av2(lane) for lane in static_map.get_scenario_lane_segments()]
        drivable = [np.asarray(area.xyz, dtype=np.float64) for area in static_map.get_scenario_vector_drivable_areas()]
        crossings = [np.concatenate([np.asarray(pc.edge1.xyz), np.asarray(pc.edge2.xyz)[::-1]], axis=0)
                     for pc in static_map.vector_pedestrian_crossings.values()]
        return cls(lanes, drivable, crossings)

    def extract(self, city_SE3_ego: FloatArray, roi: Roi) -> FrameElements:
        """The map elements of the keyframe whose ego pose is `city_SE3_ego` (4x4)."""
        rotation, translation = city_SE3_ego[:3, :3], city_SE3_ego[:3, 3]
        # av2's SE3.inverse, written out: ego_SE3_city
        ego_R_city = rotation.T
        ego_t_city = exact.matmul(ego_R_city, -translation)
        patch = city_patch(rotation, translation, roi)

        crossings = self._ped_crossings(ego_R_city, ego_t_city, patch, roi)
        boundary_lines = self._boundaries(ego_R_city, ego_t_city, patch, roi)
        dividers = local_dividers(self.lane_graph.paths(patch), patch, ego_R_city, ego_t_city)
        dividers = drop_boundary_dividers(dividers, boundary_lines)
        return FrameElements(
            ped_crossings=tuple(crossings),
            dividers=tuple(np.ascontiguousarray(d[:, :2]) for d in dividers),
            boundaries=tuple(shapely.get_coordinates(line) for line in boundary_lines),
        )

    def _ped_crossings(self, ego_R_city: FloatArray, ego_t_city: FloatArray, patch: Polygon,
                       roi: Roi) -> list[FloatArray]:
        if not self._crossings_xyz:
            return []
        # coarse filter in the city frame; the margin covers the ego frame's tilt (cm at 30 m)
        x0, y0, x1, y1 = np.asarray(patch.bounds) + np.array([-1, -1, 1, 1]) * _CITY_FILTER_MARGIN_M
        b = self._crossing_bounds
        near = np.flatnonzero((b[:, 0] <= x1) & (b[:, 2] >= x0) & (b[:, 1] <= y1) & (b[:, 3] >= y0))
        out = []
        for i in near:
            ego_xyz = exact.rotate(self._crossings_xyz[i], ego_R_city) + ego_t_city
            line = contours.ped_crossing_contour(Polygon(ego_xyz[:, :2]), roi)
            if line is not None:
                out.append(shapely.get_coordinates(line))
        return out

    def _boundaries(self, ego_R_city: FloatArray, ego_t_city: FloatArray, patch: Polygon,
                    roi: Roi) -> list[BaseGeometry]:
        hits = np.sort(self._area_tree.query(patch, predicate="intersects"))
        if len(hits) == 0:
            return []
        clipped = shapely.intersection(self._areas[hits], patch)
        parts: list[BaseGeometry] = []
        for piece in clipped:
            ego = _area_to_ego(piece, ego_R_city, ego_t_city)
            if ego is not None:
                parts.append(ego)
        if not parts:
            return []
        return contours.boundary_contours(shapely.union_all(np.asarray(parts, dtype=object)), roi)


def city_patch(rotation: FloatArray, translation: FloatArray, roi: Roi) -> Polygon:
    """The ROI-sized box centred at the ego position, turned by the ego yaw (city frame).

    As nuScenes' `get_patch_coord`: axis-aligned box, then `affinity.rotate` by the yaw in degrees
    about the box centre.
    """
    x, y = float(translation[0]), float(translation[1])
    yaw_deg = yaw_of(rotation) / np.pi * 180
    patch = box(x - roi.x_extent_m / 2.0, y - roi.y_extent_m / 2.0, x + roi.x_extent_m / 2.0, y + roi.y_extent_m / 2.0)
    return affinity.rotate(patch, yaw_deg, origin=(x, y), use_radians=False)


def _to_ego(geometry: BaseGeometry, ego_R_city: FloatArray, ego_t_city: FloatArray) -> BaseGeometry:
    return shapely.transform(geometry, lambda xyz: exact.rotate(xyz, ego_R_city) + ego_t_city, include_z=True)


def _area_to_ego(piece: BaseGeometry, ego_R_city: FloatArray, ego_t_city: FloatArray) -> MultiPolygon | None:
    """MapTracker's checks on one clipped drivable area: valid pieces only, as a MultiPolygon."""
    if piece.is_empty:
        return None
    if isinstance(piece, Polygon):
        if not piece.is_valid:
            return None
        ego = _to_ego(piece, ego_R_city, ego_t_city)
        return MultiPolygon([ego]) if ego.is_valid else None
    polygons = [p for p in contours.polygons_of(piece) if p.is_valid]
    moved = [q for q in (_to_ego(p, ego_R_city, ego_t_city) for p in polygons) if q.is_valid]
    if not moved:
        return None
    multi = MultiPolygon(moved)
    return multi if multi.is_valid else None


def local_dividers(paths_city: list[FloatArray], patch: Polygon, ego_R_city: FloatArray,
                   ego_t_city: FloatArray) -> list[FloatArray]:
    """Paths clipped to the patch, in the ego frame (3-D), deduplicated and joined end to end."""
    if not paths_city:
        return []
    lines = shapely.linestrings(np.concatenate(paths_city),
                                indices=np.repeat(np.arange(len(paths_city)), [len(p) for p in paths_city]))
    clipped = shapely.intersection(lines, patch)
    parts = shapely.get_parts(clipped)
    parts = parts[(shapely.get_type_id(parts) == 1) & ~shapely.is_empty(parts)]  # LineStrings only
    if len(parts) == 0:
        return []
    ego = [_to_ego(p, ego_R_city, ego_t_city) for p in parts]
    kept = _drop_local_duplicates(np.asarray(ego, dtype=object))
    return join_ends([shapely.get_coordinates(g, include_z=True) for g in kept])


def _drop_local_duplicates(lines: NDArray) -> list[BaseGeometry]:
    """First of each group of lines whose flat-capped 0.1 m buffers overlap with IoU >= 0.9."""
    buffers = shapely.buffer(lines, LOCAL_DUPLICATE_BUFFER_M, cap_style="flat", join_style="mitre")
    first, second = STRtree(buffers).query(buffers)
    later = second > first
    first, second = first[later], second[later]
    inter = shapely.area(shapely.intersection(buffers[second], buffers[first]))
    union = shapely.area(shapely.union(buffers[second], buffers[first]))
    duplicate = inter / union >= LOCAL_DUPLICATE_IOU
    removed = np.zeros(len(lines), dtype=bool)
    kept = []
    for i in range(len(lines)):
        if removed[i]:
            continue
        kept.append(lines[i])
        removed[second[(first == i) & duplicate]] = True
    return kept


def join_ends(lines: list[FloatArray], eps_m: float = JOIN_ENDS_M) -> list[FloatArray]:
    """MapTracker's `connect_lines`: repeatedly join the first line with the first later one whose
    end points come within `eps_m` (begin-begin, begin-end, end-begin, end-end, in that order)."""
    lines = list(lines)
    out: list[FloatArray] = []
    while len(lines) > 1:
        first = lines[0]
        ends_a = np.stack([first[0], first[-1]])
        for i in range(1, len(lines)):
            other = lines[i]
            ends_b = np.stack([other[0], other[-1]])
            dist = np.linalg.norm(ends_a[:, None, :] - ends_b[None, :, :], axis=-1)
            if dist[0, 0] < eps_m:
                joined = np.concatenate([other[::-1], first])
            elif dist[0, 1] < eps_m:
                joined = np.concatenate([other, first])
            elif dist[1, 0] < eps_m:
                joined = np.concatenate([first, other])
            elif dist[1, 1] < eps_m:
                joined = np.concatenate([first, other[::-1]])
            else:
                continue
            lines.pop(i)
            lines[0] = joined
            break
        else:
            out.append(first)
            lines.pop(0)
    out.extend(lines)
    return out


def drop_boundary_dividers(dividers: list[FloatArray], boundaries: list[BaseGeometry]) -> list[FloatArray]:
    """Dividers lying on a boundary removed: area(buffer 0.3 ∩ buffer 0.3) > 0.2 × the shorter length."""
    if not dividers or not boundaries:
        return dividers
    div_lines = np.asarray([shapely.linestrings(d) for d in dividers], dtype=object)
    bound_lines = np.asarray(boundaries, dtype=object)
    div_buf = shapely.buffer(div_lines, ON_BOUNDARY_BUFFER_M)
    bound_buf = shapely.buffer(bound_lines, ON_BOUNDARY_BUFFER_M)
    d_idx, b_idx = STRtree(bound_buf).query(div_buf)
    if len(d_idx) == 0:
        return dividers
    overlap = shapely.area(shapely.intersection(div_buf[d_idx], bound_buf[b_idx]))
    shorter = np.minimum(shapely.length(div_lines[d_idx]), shapely.length(bound_lines[b_idx]))
    on_boundary = np.zeros(len(dividers), dtype=bool)
    on_boundary[d_idx[overlap > ON_BOUNDARY_AREA_PER_M * shorter]] = True
    return [d for d, drop in zip(dividers, on_boundary) if not drop]
