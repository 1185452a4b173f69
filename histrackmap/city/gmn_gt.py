"""GlobalMapNet's ground truth: a location's vector map as GlobalMapNet's builders make it.

Where we report GlobalMapNet's GAP (the `GMN_*` columns of a scene and of a city) the GT is its
own, not the paper protocol's per-frame GT (G-mAP keeps that: `histrackmap.city.gt`). Facts read
from its repository (Honminden/GlobalMapNet, `plugin/models/globalmapnet/map_utils/`):

nuScenes (`nusc_gt_map.py`, its default postprocess "stream"), from the location's `NuScenesMap`:
- boundary: the rings of the union of (the union of `road_segment` polygons) and (the union of
  `lane` polygons); each ring one whole polyline (first vertex repeated last), exteriors
  clockwise, holes counter-clockwise.
- divider: every `road_divider`, then every `lane_divider` line as it is.
- ped_crossing: the crossing polygons (parts apart), greedily unioned in record order with the
  later ones whose bounding box meets theirs and whose minimum rotated rectangle's long side is
  within 1 - |cos| < 0.01 of theirs (`_union_ped`); each result's exterior, counter-clockwise.
- Polygons the devkit reads invalid are made valid (`shapely.make_valid`); we keep their polygon
  parts (its code keeps a GeometryCollection whole and then fails on it).
- Order: per class by the x + y of the element's centroid (`index_map_elements`), the classes as
  its GT file lists them (boundary, divider, crossing). Order matters to GAP only on ties.

AV2 (`argo_gt_map.py`): `histrackmap.city.gmn_gt_av2`.

The STR-tree query of `_union_ped` is by bounding box (shapely 1.8's `STRtree.query`); candidates
are visited in record order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.types import MapClass

FloatArray = NDArray[np.float64]
PARALLEL_TOLERANCE = 0.01  # 1 - |cos| of the long sides (about 8 degrees)
GMN_CLASS_ORDER = (MapClass.BOUNDARY, MapClass.DIVIDER, MapClass.PED_CROSSING)  # as its GT files list them


@dataclass(frozen=True, eq=False)
class GmnMap:
    """A map's GT elements in GlobalMapNet's order: class id and (N, 2) polyline each."""

    class_ids: NDArray[np.int64]
    lines: tuple[FloatArray, ...]

    def __post_init__(self) -> None:
        if len(self.class_ids) != len(self.lines):
            raise ValueError(f"GmnMap: {len(self.class_ids)} class ids for {len(self.lines)} lines")

    def __len__(self) -> int:
        return len(self.lines)

    def of_class(self, class_id: int) -> list[FloatArray]:
        return [line for c, line in zip(self.class_ids, self.lines) if c == class_id]

    def meeting(self, area: shapely.Geometry) -> NDArray[np.int64]:
        """Indices of the elements that meet `area` (what a cut to it keeps something of)."""
        if len(self.lines) == 0 or area.is_empty:
            return np.zeros(0, dtype=np.int64)
        tree = shapely.STRtree(np.array([shapely.LineString(line) for line in self.lines], dtype=object))
        return np.sort(tree.query(area, predicate="intersects")).astype(np.int64)

    def subset(self, indices: NDArray[np.int64]) -> "GmnMap":
        return GmnMap(self.class_ids[indices], tuple(self.lines[k] for k in indices))


def ordered_map(by_class: dict[int, list[shapely.LineString]], *, sort_by_centroid: bool) -> GmnMap:
    """Elements of the classes in `GMN_CLASS_ORDER`, each class by the x + y of its elements' centroid
    (a stable sort) when `sort_by_centroid`."""
    classes, lines = [], []
    for c in GMN_CLASS_ORDER:
        members = by_class.get(int(c), [])
        if sort_by_centroid and members:
            centroids = shapely.get_coordinates(shapely.centroid(np.array(members, dtype=object)))
            members = [members[k] for k in np.argsort(centroids[:, 0] + centroids[:, 1], kind="stable")]
        for line in members:
            classes.append(int(c))
            lines.append(shapely.get_coordinates(line)[:, :2].astype(np.float64))
    return GmnMap(np.array(classes, dtype=np.int64), tuple(lines))


def polygon_parts(geometry: shapely.Geometry) -> list[shapely.Polygon]:
    """The non-empty valid polygons of a geometry (a multi-geometry's parts apart)."""
    return [p for p in shapely.get_parts(geometry) if p.geom_type == "Polygon" and not p.is_empty and p.is_valid]


def oriented_line(ring: shapely.LinearRing, *, ccw: bool) -> shapely.LineString:
    """A ring as a closed LineString turning the given way."""
    xy = shapely.get_coordinates(ring)
    return shapely.LineString(xy if ring.is_ccw == ccw else xy[::-1])


def area_contours(areas: list[shapely.Polygon]) -> list[shapely.LineString]:
    """Every exterior clockwise, then every hole counter-clockwise (the drivable area on the right)."""
    exteriors = [oriented_line(p.exterior, ccw=False) for p in areas]
    holes = [oriented_line(hole, ccw=True) for p in areas for hole in p.interiors]
    return exteriors + holes


def _long_side(polygon: shapely.Geometry) -> FloatArray:
    rectangle = shapely.get_coordinates(shapely.oriented_envelope(polygon))[:3]
    sides = np.diff(rectangle, axis=0)
    return sides[int(np.argmax(np.linalg.norm(sides, axis=1)))]


def _parallel(u: FloatArray, v: FloatArray) -> bool:
    cos = float(u @ v) / (float(np.linalg.norm(u)) * float(np.linalg.norm(v)))
    return 1.0 - abs(cos) < PARALLEL_TOLERANCE


def union_crossings(polygons: list[shapely.Polygon]) -> list[shapely.Polygon]:
    """Near-parallel crossings whose boxes meet, unioned greedily in record order (`_union_ped`)."""
    if not polygons:
        return []
    tree = shapely.STRtree(np.array(polygons, dtype=object))
    taken = np.zeros(len(polygons), dtype=bool)
    merged: list[shapely.Geometry] = []
    for i, polygon in enumerate(polygons):
        if taken[i]:
            continue
        taken[i] = True
        side = _long_side(polygon)
        union = polygon
        for j in np.sort(tree.query(polygon)):
            if taken[j] or not _parallel(side, _long_side(polygons[j])):
                continue
            union = shapely.union(union, polygons[j])
            taken[j] = True
        merged.append(union)
    return [p for g in merged for p in polygon_parts(g)]


def _nuscenes_layers(dataroot: Path, location: str) -> dict[str, list[shapely.Geometry]]:
    from nuscenes.map_expansion.map_api import NuScenesMap

    nusc_map = NuScenesMap(dataroot=str(dataroot), map_name=location)
    layers: dict[str, list[shapely.Geometry]] = {}
    for name in ("road_divider", "lane_divider"):
        layers[name] = [nusc_map.extract_line(record["line_token"]) for record in getattr(nusc_map, name)]
    for name in ("road_segment", "lane", "ped_crossing"):
        polygons: list[shapely.Geometry] = []
        for record in getattr(nusc_map, name):
            polygon = nusc_map.extract_polygon(record["polygon_token"])
            polygons.extend(polygon_parts(shapely.make_valid(polygon)) if not polygon.is_valid else [polygon])
        layers[name] = polygons
    return layers


def nuscenes_gmn_map(dataroot: Path | str, location: str) -> GmnMap:
    """The nuScenes location's GT map as GlobalMapNet's `gen_nusc_gt_map(..., postprocess="stream")`."""
    layers = _nuscenes_layers(Path(dataroot), location)
    roads = shapely.union_all(np.array(layers["road_segment"], dtype=object))
    lanes = shapely.union_all(np.array(layers["lane"], dtype=object))
    drivable = polygon_parts(shapely.union_all(np.array([roads, lanes], dtype=object)))
    dividers = [part for line in layers["road_divider"] + layers["lane_divider"] for part in shapely.get_parts(line)
                if not part.is_empty and part.is_valid]
    crossings = union_crossings([p for g in layers["ped_crossing"] for p in polygon_parts(g)])
    by_class = {int(MapClass.BOUNDARY): area_contours(drivable), int(MapClass.DIVIDER): dividers,
                int(MapClass.PED_CROSSING): [oriented_line(p.exterior, ccw=True) for p in crossings]}
    return ordered_map(by_class, sort_by_centroid=True)
