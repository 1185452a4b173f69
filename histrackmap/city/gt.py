"""The city's ground truth: the location's map restricted to the area its scenes drove, one
instance per map element.

Every frame's GT instances are the location's map elements clipped to that frame's ROI
(docs/data.md), so the union of a scene's observations of a GT track, put in the location frame, is
that element inside the scene's driven area. The union of lines is our scene merge's
(`histrackmap.merge.lines.merge_line_track`, with `GT_MERGE`'s 0.3 m buffers: GT observations
of one element overlap within centimetres, so stitching them gives the sub-polyline they cover, rings closed
where a boundary comes round; a geometric union would fragment at every clip point); crossings
are unioned as polygons on a 1 mm grid (`GRID_M`). Folding scenes one by one: each track joins
the existing city GT element of its class, from other scenes, it shares the longest stretch with
(lines: at least `min(SHARED_LINE_M, half the shorter length)` within `SAME_M` of each other;
crossings: an overlap of at least `SHARED_AREA` of the smaller): the same map element seen from
two scenes is one GT instance. Elements that only touch (dividers end to end, crossing lines) stay
apart, and so do the tracks of one scene (its GT tracker's instances, as the scene's G-mAP has
them) and the elements a track overlaps besides the one it joins: joining them would make GT
instances no scene's tracks have, which G-mAP's directed cost (GT points to the prediction) can
only score as misses.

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
from histrackmap.merge.config import MergeConfig
from histrackmap.merge.lines import BUFFER_QUAD_SEGS, merge_line_track
from histrackmap.types import MapClass

GRID_M = 1e-3
SAME_M = 0.5  # two scenes' GT of one element differ by ~0.1 m in nuScenes (LiDAR vs ego yaw in local2global)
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


GT_MERGE = MergeConfig(buffer_m=0.3, working_tolerance_m=0.001, close_ring_gap_m=0.05, simplify_m=0.0)


def _stitched_lines(class_id: int, geometries: list[shapely.Geometry]) -> shapely.Geometry:
    """The observations (or parts of elements) stitched into as few polylines as they allow."""
    lines = [shapely.get_coordinates(p) for g in geometries for p in shapely.get_parts(g) if p.length > 0]
    if not lines:
        return shapely.LineString()
    buffers = shapely.buffer(np.array([shapely.linestrings(xy) for xy in lines], dtype=object), GT_MERGE.buffer_m,
                             quad_segs=BUFFER_QUAD_SEGS)
    pieces = merge_line_track(lines, list(range(len(lines))), buffers, boundary=class_id == MapClass.BOUNDARY,
                              config=GT_MERGE)
    parts = [shapely.LineString(piece.coords[:, :2]) for piece in pieces]
    parts = [p for p in parts if p.length >= MIN_PIECE_M]
    if not parts:
        return shapely.LineString()
    return parts[0] if len(parts) == 1 else shapely.MultiLineString(parts)


def _clean_polygons(geometry: shapely.Geometry) -> shapely.Geometry:
    parts = [p for p in shapely.get_parts(geometry) if p.geom_type == "Polygon" and p.area > 0]
    if not parts:
        return shapely.Polygon()
    return parts[0] if len(parts) == 1 else shapely.MultiPolygon(parts)


def union_of(class_id: int, geometries: list[shapely.Geometry]) -> shapely.Geometry:
    """The union of observations of one element: crossings on a 1 mm grid, lines stitched."""
    if class_id != MapClass.PED_CROSSING:
        return _stitched_lines(class_id, geometries)
    return _clean_polygons(shapely.union_all(np.array(geometries, dtype=object), grid_size=GRID_M))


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


SAMPLE_STEP_M = 0.1


def shared_part(class_id: int, a: shapely.Geometry, b: shapely.Geometry) -> float:
    """What two observations of one class share, 0 when they are not the same element: lines, the
    length of `a` within `SAME_M` of `b` (points every `SAMPLE_STEP_M`), at least
    `min(SHARED_LINE_M, half the shorter length)`; crossings, the overlap area, at least
    `SHARED_AREA` of the smaller."""
    if class_id == MapClass.PED_CROSSING:
        shared = shapely.area(shapely.intersection(a, b))
        return shared if shared > 0 and shared >= SHARED_AREA * min(a.area, b.area) else 0.0
    points = shapely.line_interpolate_point(a, np.arange(0.0, a.length + SAMPLE_STEP_M / 2, SAMPLE_STEP_M))
    shared = SAMPLE_STEP_M * max(int(np.count_nonzero(shapely.dwithin(b, points, SAME_M))) - 1, 0)
    return shared if shared > 0 and shared >= min(SHARED_LINE_M, 0.5 * min(a.length, b.length)) else 0.0


def same_element(class_id: int, a: shapely.Geometry, b: shapely.Geometry) -> bool:
    return shared_part(class_id, a, b) > 0


def _boxes_meet(geometry: shapely.Geometry, box: NDArray[np.float64]) -> bool:
    x0, y0, x1, y1 = shapely.bounds(geometry)
    return bool(x0 <= box[2] and x1 >= box[0] and y0 <= box[3] and y1 >= box[1])


def fold_gt(city: CityGT, scene_id: str, frames: pa.Table, gt_instances: pa.Table) -> CityGT:
    """`city` with the scene's GT tracks joined in (a new CityGT)."""
    return fold_gt_tracks(city, scene_id, scene_gt_tracks(frames, gt_instances), frames.num_rows)


def fold_gt_tracks(city: CityGT, scene_id: str, tracks: list[tuple[int, int, shapely.Geometry]], n_frames: int
                   ) -> CityGT:
    """`city` with a scene's GT tracks (`scene_gt_tracks`) joined in (a new CityGT)."""
    if not tracks:
        raise CityError(f"scene {scene_id}: gt_instances: no ground-truth element within the ROI of any of its "
                        f"{n_frames} frames, so its poses do not lie on the {city.location} map "
                        "(a pose file of another city?)")
    elements = list(city.elements)
    next_id = city.next_id
    # candidates are the elements of other scenes (the tracks' own new elements name this scene), by box: an
    # index of the elements as they were before this scene (a joined one names this scene from then on)
    tree = shapely.STRtree(np.array([e.geometry for e in elements], dtype=object)) if elements else None
    for cls, _, geometry in tracks:
        near = shapely.bounds(geometry) + np.array([-SAME_M, -SAME_M, SAME_M, SAME_M])
        found = tree.query(shapely.box(*near)) if tree is not None else ()
        shared = {int(k): shared_part(cls, geometry, elements[k].geometry) for k in sorted(found)
                  if elements[k].class_id == cls and scene_id not in elements[k].scenes
                  and _boxes_meet(elements[k].geometry, near)}
        shared = {k: v for k, v in shared.items() if v > 0}
        if not shared:
            elements.append(GtElement(next_id, cls, geometry, (scene_id,)))
            next_id += 1
            continue
        k = max(shared, key=lambda j: (shared[j], -elements[j].gt_id))
        keep = elements[k]
        elements[k] = GtElement(keep.gt_id, cls, union_of(cls, [keep.geometry, geometry]), keep.scenes + (scene_id,))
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
