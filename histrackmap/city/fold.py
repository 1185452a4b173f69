"""`fold_scene`: one scene's global map folded into its location's city map (GlobalMapNet's map
builder, scene by scene, plus observation evidence).

Per class, as GlobalMapNet's `match_replace` does frame by frame: the city elements are cut to
the scene's driven area (the longest piece inside it is what is matched), the scene's elements
are matched to them by the Hungarian algorithm on the two-way mean point-to-line distance
(`distance`), a pair within the class's threshold is spliced (`splice`; of two matched crossings
one under `CROSSING_PARTIAL` of the other's area is a partial view: the fuller one is kept); an unmatched scene
element becomes a new city element with the next id. Evidence: a matched city element gains an
observation and the scene; an unmatched one that lies in the scene's driven area (at least
`seen_fraction` of its length, or area for crossings) gains a drive past unseen, and one driven
past unseen often enough is dropped (`CityConfig.drop_*`). Last, duplicates: among the elements
this scene touched and their neighbours, by descending score, one that duplicates a kept one
(`CityConfig.dedup`: mostly inside its buffer, or GlobalMapNet's buffer IoU > 0.1) is removed
and its scenes credited to the kept one (GlobalMapNet's `map_nms_purge`, confidence mode).

Ids are stable: an element keeps its id for as long as it exists; ids are never reused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import shapely
from numpy.typing import NDArray

from histrackmap.city.config import CityConfig
from histrackmap.city.distance import hungarian_pairs, two_way_cost
from histrackmap.city.region import driven_area
from histrackmap.city.splice import (average_rings, average_splice, fused_score, mean_splice, replace_splice,
                                     simplify_line)
from histrackmap.city.state import CityElement, CityError, CityMap, FoldedScene
from histrackmap.merge.geoparquet import frame_name_of, to_shapely
from histrackmap.types import MapClass
from data_specs.common import poses_to_numpy

FloatArray = NDArray[np.float64]
CROSSING_PARTIAL = 0.8  # a matched crossing under this fraction of the other's area is a partial view


@dataclass(frozen=True)
class FoldStats:
    """What one fold step did."""

    scene_id: str
    n_matched: int
    n_new: int
    n_unseen: int  # elements driven past unseen this step
    n_dropped: int  # dropped for being unseen too often
    n_deduped: int


def _scene_elements(scene_map: pa.Table) -> list[tuple[int, FloatArray, float]]:
    """(class id, coordinates, score) of each row; a crossing's exterior ring."""
    geoms = to_shapely(scene_map)
    classes = scene_map.column("class_id").to_numpy().astype(np.int64)
    scores = scene_map.column("score").to_numpy().astype(np.float64)
    out = []
    for cls, geom, score in zip(classes, geoms, scores):
        ring = geom.exterior if cls == MapClass.PED_CROSSING else geom
        out.append((int(cls), shapely.get_coordinates(ring), float(score)))
    return out


def _check_scene(city: CityMap, scene_id: str, scene_map: pa.Table, frames: pa.Table) -> None:
    where = f"scene {scene_id}"
    if frames.num_rows == 0:
        raise CityError(f"{where}: frames: no frames, so no driven area to fold")
    datasets = set(frames.column("dataset").to_pylist())
    locations = set(frames.column("location").to_pylist())
    if datasets != {city.dataset} or locations != {city.location}:
        raise CityError(f"{where}: frames.location: {sorted(datasets)}/{sorted(locations)} is not the city "
                        f"{city.dataset}/{city.location}")
    if scene_id in city.scene_ids():
        raise CityError(f"{where}: already folded into the {city.location} city map")
    frame = frame_name_of(scene_map)
    if frame != city.frame:
        raise CityError(f"{where}: global_map geo.frame {frame!r} is not the city's frame {city.frame!r}")
    if scene_map.num_rows == 0:
        raise CityError(f"{where}: global_map is empty (no element to fold): a scene that drove the "
                        f"{city.location} area and saw nothing would mark every element there unseen")
    scenes = set(scene_map.column("scene_id").to_pylist())
    if scenes != {scene_id}:
        raise CityError(f"{where}: global_map.scene_id holds {sorted(scenes)}")


def _inside_part(element: CityElement, area: shapely.Geometry, prepared_area: shapely.Geometry
                 ) -> tuple[FloatArray | None, float]:
    """The longest piece of the element inside the area (a ring for crossings) and the fraction of
    its length (area, crossings) inside."""
    geom = element.geometry()
    if not shapely.intersects(prepared_area, geom):
        return None, 0.0
    part = shapely.intersection(geom, area)
    if element.is_crossing:
        fraction = part.area / max(geom.area, 1e-12)
        polys = [g for g in shapely.get_parts(part) if g.geom_type == "Polygon" and g.area > 0]
        if not polys:
            return None, fraction
        return shapely.get_coordinates(max(polys, key=lambda g: g.area).exterior), fraction
    fraction = part.length / max(geom.length, 1e-12)
    pieces = [g for g in shapely.get_parts(shapely.line_merge(part) if part.geom_type == "MultiLineString" else part)
              if g.geom_type == "LineString" and g.length > 0]
    if not pieces:
        return None, fraction
    return shapely.get_coordinates(max(pieces, key=lambda g: g.length)), fraction


def _near_area(elements: tuple[CityElement, ...], area: shapely.Geometry) -> list[CityElement]:
    """The elements whose geometry meets the driven area (an STRtree query, in element order)."""
    if not elements:
        return []
    tree = shapely.STRtree(np.array([e.geometry() for e in elements], dtype=object))
    return [elements[k] for k in sorted(tree.query(area, predicate="intersects"))]


def _splice(element: CityElement, xy: FloatArray, score: float, scene_id: str, config: CityConfig) -> CityElement:
    if element.is_crossing:
        old_area, new_area = shapely.Polygon(element.xy).area, shapely.Polygon(xy).area
        if min(old_area, new_area) < CROSSING_PARTIAL * max(old_area, new_area):  # one view is partial: keep the fuller
            new_xy = element.xy if old_area >= new_area else xy
        else:
            new_xy = average_rings(element.xy, float(element.n_observed), xy) if config.splice != "replace" else xy
        if config.simplify_m > 0:
            new_xy = shapely.get_coordinates(shapely.simplify(shapely.Polygon(new_xy), config.simplify_m).exterior)
        weights = np.full(len(new_xy), float(element.n_observed + 1))
    elif config.splice == "average":
        new_xy, weights = average_splice(element.xy, element.weights, xy, config.simplify_m)
    elif config.splice == "mean":
        new_xy, weights = mean_splice(element.xy, element.weights, xy, config.simplify_m, config.mean_reach_m)
    else:
        new_xy = replace_splice(element.xy, xy, config.simplify_m)
        weights = np.ones(len(new_xy))
    return element.replace(xy=new_xy, weights=weights, score=fused_score(element.score, score, new_xy, xy, config.score),
                           n_observed=element.n_observed + 1, scenes=element.scenes + (scene_id,))


def _dedup(elements: dict[int, CityElement], touched: set[int], new: set[int], config: CityConfig) -> int:
    """Greedy duplicate suppression around the touched elements (in place); returns how many went.
    Only the touched elements and those within two buffers of them are buffered. Two elements the
    scene just started (`new`) are never each other's duplicates: they are two elements of one
    scene map, which its own merge has made."""
    removed = 0
    for cls in MapClass:
        radius = config.dedup_buffer_m[int(cls)] if config.dedup == "iou" else config.dedup_covered_buffer_m
        ids = [i for i, e in elements.items() if e.class_id == cls]
        mine = sorted(touched.intersection(ids))
        if not mine:
            continue
        geoms = np.array([elements[i].geometry() for i in ids], dtype=object)
        tree = shapely.STRtree(geoms)
        index_of = {element_id: k for k, element_id in enumerate(ids)}
        near = set(mine)
        for element_id in mine:
            near.update(ids[k] for k in tree.query(geoms[index_of[element_id]], predicate="dwithin", distance=2 * radius))
        near_ids = sorted(near)
        buffers = dict(zip(near_ids, shapely.buffer(np.array([elements[i].geometry() for i in near_ids], dtype=object),
                                                    radius)))
        order = sorted(near_ids, key=lambda i: (-elements[i].score, i))
        gone: set[int] = set()
        for position, a in enumerate(order):
            if a in gone:
                continue
            for b in order[position + 1:]:  # lower-ranked ones only: a suppresses, never the reverse
                if b in gone or (a not in touched and b not in touched) or (a in new and b in new):
                    continue
                if not shapely.intersects(buffers[a], buffers[b]):
                    continue
                inter = shapely.area(shapely.intersection(buffers[a], buffers[b]))
                if config.dedup == "iou":
                    duplicate = inter / (shapely.area(shapely.union(buffers[a], buffers[b])) + 1e-9) > config.dedup_iou
                else:
                    duplicate = inter / (shapely.area(buffers[b]) + 1e-9) > config.dedup_covered
                if duplicate:
                    gone.add(b)
                    keep = elements[a]
                    extra = tuple(s for s in elements[b].scenes if s not in keep.scenes)
                    elements[a] = keep.replace(scenes=keep.scenes + extra, n_observed=keep.n_observed + len(extra))
        for b in gone:
            del elements[b]
        removed += len(gone)
    return removed


def fold_scene(city: CityMap, scene_id: str, scene_map: pa.Table, frames: pa.Table, config: CityConfig
               ) -> tuple[CityMap, FoldStats]:
    """`city` with the scene's global map folded in (a new CityMap; `city` is not changed)."""
    _check_scene(city, scene_id, scene_map, frames)
    poses = poses_to_numpy(frames.column("ego2global"))
    area = driven_area(poses, config.roi)
    prepared = area
    shapely.prepare(prepared)
    elements = {e.element_id: e for e in city.elements}
    scene = _scene_elements(scene_map)
    next_id = city.next_id
    touched: set[int] = set()
    n_matched = n_new = n_unseen = 0
    nearby = _near_area(city.elements, area)
    for cls in MapClass:
        city_ids, city_parts = [], []
        seen_ids = []
        for element in nearby:
            if element.class_id != cls:
                continue
            part, fraction = _inside_part(element, area, prepared)
            if part is not None and len(part) >= 2:
                city_ids.append(element.element_id)
                city_parts.append(part)
            if fraction >= config.seen_fraction:
                seen_ids.append(element.element_id)
        rows = [k for k, (c, _, _) in enumerate(scene) if c == cls]
        threshold = config.match_distance_m[int(cls)]
        cost = two_way_cost(city_parts, [scene[k][1] for k in rows], config.sample_points, threshold)
        pairs = hungarian_pairs(cost, threshold)
        matched_rows = set()
        for i, j in pairs:
            _, xy, score = scene[rows[j]]
            element_id = city_ids[i]
            elements[element_id] = _splice(elements[element_id], xy, score, scene_id, config)
            touched.add(element_id)
            matched_rows.add(j)
        n_matched += len(pairs)
        matched_ids = {city_ids[i] for i, _ in pairs}
        if config.absorb:  # a second piece of the scene along a city element refines it, not a duplicate
            for j in range(len(rows)):
                if j in matched_rows or cost.shape[0] == 0 or not np.isfinite(cost[:, j]).any():
                    continue
                i = int(np.argmin(cost[:, j]))
                if cost[i, j] > threshold:
                    continue
                _, xy, score = scene[rows[j]]
                element = elements[city_ids[i]]
                spliced = _splice(element, xy, score, scene_id, config)
                elements[city_ids[i]] = element.replace(xy=spliced.xy, weights=spliced.weights)
                matched_rows.add(j)
                matched_ids.add(city_ids[i])
        for element_id in seen_ids:
            if element_id not in matched_ids:
                elements[element_id] = elements[element_id].replace(n_unseen=elements[element_id].n_unseen + 1)
                n_unseen += 1
        for j, k in enumerate(rows):
            if j in matched_rows:
                continue
            _, xy, score = scene[k]
            if cls != MapClass.PED_CROSSING:
                xy = simplify_line(xy, config.simplify_m)
            elements[next_id] = CityElement(next_id, int(cls), xy, np.ones(len(xy)), score, 1, 0, (scene_id,))
            touched.add(next_id)
            next_id += 1
            n_new += 1
    dropped = [i for i, e in elements.items()
               if e.n_unseen >= config.drop_after_unseen and e.n_unseen > config.drop_unseen_ratio * e.n_observed]
    for element_id in dropped:
        del elements[element_id]
        touched.discard(element_id)
    n_deduped = _dedup(elements, touched, set(range(city.next_id, next_id)), config)
    start_ns = int(frames.column("timestamp_ns").to_numpy().min())
    folded = FoldedScene(scene_id, start_ns, frames.num_rows, area, poses[:, :2, 3].copy())
    new_city = CityMap(city.dataset, city.location, city.frame,
                       tuple(elements[i] for i in sorted(elements)), city.scenes + (folded,), next_id,
                       city.n_dropped + len(dropped))
    return new_city, FoldStats(scene_id, n_matched, n_new, n_unseen, len(dropped), n_deduped)
