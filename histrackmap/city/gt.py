"""The city's ground truth: the location's map restricted to the area its scenes drove, one
instance per map element.

Every frame's GT instances are the location's map elements clipped to that frame's ROI
(data.md), so the union of a scene's observations of a GT track, put in the location frame, is
that element inside the scene's driven area. Folding scenes one by one: each track's union
(computed on a 1 mm grid, `GRID_M`, so that the same map geometry seen from two poses coincides)
joins the existing city GT element of its class it shares a stretch with (lines: at least
`min(SHARED_LINE_M, half the shorter length)` within `SAME_M` of each other; crossings: an
overlap of at least `SHARED_AREA` of the smaller), and elements it bridges are joined into one:
the same map element seen from two scenes (or lost and found again by one scene's GT tracker)
is one GT instance. Elements that only touch (dividers end to end, crossing lines) stay apart.

Bad input: a scene whose frames see no GT element at all is refused (its poses do not lie on the
location's map: a pose file of another city, or an empty map).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import shapely
from numpy.typing import NDArray

from data_specs.common import points_to_numpy, poses_to_numpy
from histrackmap.city.state import CityError
from histrackmap.types import MapClass

GRID_M = 1e-3
SAME_M = 0.05
SHARED_LINE_M = 1.0
SHARED_AREA = 0.25
MIN_PIECE_M = 0.1  # union slivers shorter than this are dropped from a line element


@dataclass(frozen=True, eq=False)
class GtElement:
    """One map element of the city GT: lines as (Multi)LineString, crossings as (Multi)Polygon."""

    gt_id: int
    class_id: int
    geometry: shapely.Geometry
    scenes: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class CityGT:
    dataset: str
    location: str
    elements: tuple[GtElement, ...] = ()
    next_id: int = 0


def _clean_lines(geometry: shapely.Geometry) -> shapely.Geometry:
    merged = shapely.line_merge(geometry) if geometry.geom_type != "LineString" else geometry
    parts = [p for p in shapely.get_parts(merged) if p.geom_type == "LineString" and p.length >= MIN_PIECE_M]
    if not parts:
        return shapely.LineString()
    return parts[0] if len(parts) == 1 else shapely.MultiLineString(parts)


def _clean_polygons(geometry: shapely.Geometry) -> shapely.Geometry:
    parts = [p for p in shapely.get_parts(geometry) if p.geom_type == "Polygon" and p.area > 0]
    if not parts:
        return shapely.Polygon()
    return parts[0] if len(parts) == 1 else shapely.MultiPolygon(parts)


def union_of(class_id: int, geometries: list[shapely.Geometry]) -> shapely.Geometry:
    """The union of observations of one element (1 mm grid), tidied."""
    union = shapely.union_all(np.array(geometries, dtype=object), grid_size=GRID_M)
    return _clean_polygons(union) if class_id == MapClass.PED_CROSSING else _clean_lines(union)


def scene_gt_tracks(frames: pa.Table, gt_instances: pa.Table) -> list[tuple[int, int, shapely.Geometry]]:
    """(class id, gt_track_id, union of the track's observations in the location frame) per GT track."""
    if gt_instances.num_rows == 0:
        return []
    if gt_instances.column("gt_track_id").null_count:
        row = int(np.flatnonzero(pc.is_null(gt_instances.column("gt_track_id")).to_numpy(zero_copy_only=False))[0])
        scene = gt_instances.column("scene_id")[row].as_py()
        raise CityError(f"scene {scene}: gt_instances.gt_track_id, row {row}: null (run the gt_tracks stage first)")
    flat, offsets = points_to_numpy(gt_instances.column("points"))
    frame_of_row = gt_instances.column("frame_index").to_numpy().astype(np.int64)
    frame_index = frames.column("frame_index").to_numpy().astype(np.int64)
    poses = poses_to_numpy(frames.column("local2global"))[np.searchsorted(frame_index, frame_of_row)]
    owner = np.repeat(np.arange(len(frame_of_row)), np.diff(offsets))
    world = np.einsum("nij,nj->ni", poses[owner, :2, :2], flat) + poses[owner, :2, 3]
    classes = gt_instances.column("class_id").to_numpy().astype(np.int64)
    tracks = gt_instances.column("gt_track_id").to_numpy().astype(np.int64)
    lines = shapely.linestrings(world, indices=np.repeat(np.arange(len(classes)), np.diff(offsets)))
    out = []
    for cls, track in sorted(set(zip(classes.tolist(), tracks.tolist()))):
        rows = np.flatnonzero((classes == cls) & (tracks == track))
        if cls == MapClass.PED_CROSSING:
            observations = [shapely.make_valid(shapely.Polygon(shapely.get_coordinates(lines[r]))) for r in rows]
        else:
            observations = list(lines[rows])
        geometry = union_of(cls, observations)
        if not geometry.is_empty:
            out.append((cls, track, geometry))
    return out


def same_element(class_id: int, a: shapely.Geometry, b: shapely.Geometry) -> bool:
    """True when two observations of one class share a stretch (lines) or an area (crossings)."""
    if class_id == MapClass.PED_CROSSING:
        shared = shapely.area(shapely.intersection(a, b))
        return shared >= SHARED_AREA * min(a.area, b.area) and shared > 0
    shared = shapely.length(shapely.intersection(a, shapely.buffer(b, SAME_M)))
    return shared >= min(SHARED_LINE_M, 0.5 * min(a.length, b.length))


def fold_gt(city: CityGT, scene_id: str, frames: pa.Table, gt_instances: pa.Table) -> CityGT:
    """`city` with the scene's GT tracks joined in (a new CityGT)."""
    tracks = scene_gt_tracks(frames, gt_instances)
    if not tracks:
        raise CityError(f"scene {scene_id}: gt_instances: no ground-truth element within the ROI of any of its "
                        f"{frames.num_rows} frames, so its poses do not lie on the {city.location} map "
                        "(a pose file of another city?)")
    elements = list(city.elements)
    next_id = city.next_id
    for cls, _, geometry in tracks:
        same_class = [k for k, e in enumerate(elements) if e.class_id == cls]
        candidates = []
        if same_class:
            tree = shapely.STRtree([elements[k].geometry for k in same_class])
            hits = tree.query(geometry, predicate="dwithin", distance=SAME_M)
            candidates = [same_class[h] for h in sorted(hits)
                          if same_element(cls, geometry, elements[same_class[h]].geometry)]
        if not candidates:
            elements.append(GtElement(next_id, cls, geometry, (scene_id,)))
            next_id += 1
            continue
        keep = elements[candidates[0]]
        scenes = list(keep.scenes)
        for k in candidates[1:]:
            scenes += [s for s in elements[k].scenes if s not in scenes]
        if scene_id not in scenes:
            scenes.append(scene_id)
        parts = [geometry] + [elements[k].geometry for k in candidates]
        elements[candidates[0]] = GtElement(keep.gt_id, cls, union_of(cls, parts), tuple(scenes))
        for k in sorted(candidates[1:], reverse=True):
            del elements[k]
    elements.sort(key=lambda e: e.gt_id)
    return CityGT(city.dataset, city.location, tuple(elements), next_id)


def gt_table_columns(city: CityGT) -> dict[str, pa.Array]:
    """Columns of the city_gt table (data_specs.city_map.GT_SCHEMA)."""
    elements = city.elements
    return {
        "dataset": pa.array([city.dataset] * len(elements), pa.string()),
        "location": pa.array([city.location] * len(elements), pa.string()),
        "gt_id": pa.array([e.gt_id for e in elements], pa.int64()),
        "class_id": pa.array([e.class_id for e in elements], pa.int8()),
        "n_scenes": pa.array([len(e.scenes) for e in elements], pa.int32()),
        "scenes": pa.array([list(e.scenes) for e in elements], pa.list_(pa.string())),
        "geometry": pa.array([shapely.to_wkb(e.geometry) for e in elements], pa.binary()),
    }


def gt_from_table(table: pa.Table, next_id: int) -> CityGT:
    rows = table.to_pylist()
    geoms = shapely.from_wkb([r["geometry"] for r in rows]) if rows else []
    elements = tuple(GtElement(r["gt_id"], r["class_id"], g, tuple(r["scenes"])) for r, g in zip(rows, geoms))
    dataset = rows[0]["dataset"] if rows else ""
    location = rows[0]["location"] if rows else ""
    return CityGT(dataset, location, elements, next_id)


def element_lines(element: GtElement) -> list[NDArray[np.float64]]:
    """The element's polylines: its line parts, or each crossing part's exterior ring."""
    parts = shapely.get_parts(element.geometry)
    if element.class_id == MapClass.PED_CROSSING:
        return [shapely.get_coordinates(p.exterior) for p in parts]
    return [shapely.get_coordinates(p) for p in parts]
