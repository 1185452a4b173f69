"""nuScenes map expansion (v1.3 JSON) and semantic prior PNG from vector geometry.

Input: `NuScenesMapGeometry` (frozen; polygons and lines in the global map frame, metres, all
coordinates inside the canvas `[0, w] x [0, h]`). Output, under a dataroot:
- `maps/expansion/<location>.json`: the layers `NuScenesMap` reads (node, line, polygon,
  drivable_area, road_segment, road_block, lane, ped_crossing, walkway, stop_line, carpark_area,
  road_divider, lane_divider, traffic_light, canvas_edge, connectivity, arcline_path_3,
  lane_connector, version "1.3"). Every vertex is its own node; tokens are hyphenated UUIDs derived
  from the location and the record's position, so the same input gives the same bytes.
- the semantic prior PNG (`maps/<token>.png`, 0.1 m per pixel as the devkit's `MapMask` assumes,
  255 on drivable area, row 0 at the top of the canvas).

Lanes with a centerline get `arcline_path_3` entries (one straight `LSR` path per centerline
segment, radius 999.999 and zero-length arcs, as the real maps write straight lanes) and every lane
gets a `connectivity` entry from its `incoming` / `outgoing` lane indices.
"""

from __future__ import annotations

import json
import math
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from shapely.geometry import MultiPolygon, Polygon
from shapely.ops import unary_union

LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
MAP_VERSION = "1.3"
PRIOR_RESOLUTION_M = 0.1  # the devkit's MapMask assumes 10 px per metre
_TOKEN_NAMESPACE = uuid.UUID("6f1d3c2a-9b7e-4f5a-8c21-3e4d5a6b7c8d")


def _points(value: object, what: str, min_points: int) -> NDArray[np.float64]:
    array = np.array(value, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"{what}: expected an (N, 2) array of x, y metres, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{what}: non-finite coordinate")
    if len(array) > 1 and np.allclose(array[0], array[-1]) and min_points >= 3:
        array = array[:-1]  # closing vertex is implicit in nuScenes polygons
    if len(array) < min_points:
        raise ValueError(f"{what}: needs at least {min_points} distinct points, got {len(array)}")
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class MapPolygon:
    """A polygon in the global map frame: exterior ring (closing point optional) and holes."""

    exterior_xy: NDArray[np.float64]
    holes_xy: tuple[NDArray[np.float64], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "exterior_xy", _points(self.exterior_xy, "polygon exterior", 3))
        object.__setattr__(self, "holes_xy", tuple(_points(h, "polygon hole", 3) for h in self.holes_xy))

    def shapely(self) -> Polygon:
        return Polygon(self.exterior_xy, list(self.holes_xy))


@dataclass(frozen=True, eq=False)
class MapLine:
    """A polyline in the global map frame (road or lane divider). `segment_type` is the paint
    type written for every node of a lane divider (e.g. SINGLE_DASHED_WHITE, DOUBLE_SOLID_YELLOW)."""

    xy: NDArray[np.float64]
    segment_type: str = "NIL"

    def __post_init__(self) -> None:
        object.__setattr__(self, "xy", _points(self.xy, "line", 2))


@dataclass(frozen=True, eq=False)
class RoadSegment:
    polygon: MapPolygon
    is_intersection: bool = False


@dataclass(frozen=True, eq=False)
class Lane:
    """A lane polygon with optional centerline (-> arcline_path_3) and connectivity (lane indices)."""

    polygon: MapPolygon
    centerline_xy: NDArray[np.float64] | None = None
    lane_type: str = "CAR"
    incoming: tuple[int, ...] = ()
    outgoing: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.centerline_xy is not None:
            object.__setattr__(self, "centerline_xy", _points(self.centerline_xy, "lane centerline", 2))


@dataclass(frozen=True, eq=False)
class NuScenesMapGeometry:
    """Vector map of one location. `drivable_areas` empty: one drivable area = union of road
    segments and lanes. `canvas_edge_m` None: the geometry's extent plus a 20 m margin."""

    road_segments: tuple[RoadSegment, ...] = ()
    lanes: tuple[Lane, ...] = ()
    drivable_areas: tuple[MapPolygon, ...] = ()
    ped_crossings: tuple[MapPolygon, ...] = ()
    walkways: tuple[MapPolygon, ...] = ()
    road_dividers: tuple[MapLine, ...] = ()
    lane_dividers: tuple[MapLine, ...] = ()
    canvas_edge_m: tuple[float, float] | None = None
    _extent: tuple[float, float, float, float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("road_segments", "lanes", "drivable_areas", "ped_crossings", "walkways",
                     "road_dividers", "lane_dividers"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        for index, lane in enumerate(self.lanes):
            for other in (*lane.incoming, *lane.outgoing):
                if not 0 <= other < len(self.lanes):
                    raise ValueError(f"lane {index}: connectivity refers to lane {other}, "
                                     f"there are {len(self.lanes)} lanes")
        arrays = [a for a in self._all_arrays()]
        if not arrays:
            raise ValueError("the map has no geometry")
        stacked = np.concatenate(arrays)
        lo, hi = stacked.min(axis=0), stacked.max(axis=0)
        object.__setattr__(self, "_extent", (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))
        if lo.min() < 0:
            raise ValueError(f"map coordinates must be >= 0 (nuScenes canvases start at 0, 0), "
                             f"got minimum {lo.tolist()}")
        if self.canvas_edge_m is not None:
            width, height = self.canvas_edge_m
            if hi[0] > width or hi[1] > height:
                raise ValueError(f"geometry extends to {hi.tolist()}, outside canvas_edge_m {self.canvas_edge_m}")

    def _all_arrays(self):  # noqa: ANN202 - generator of (N, 2) arrays
        polygons = ([s.polygon for s in self.road_segments] + [lane.polygon for lane in self.lanes]
                    + list(self.drivable_areas) + list(self.ped_crossings) + list(self.walkways))
        for polygon in polygons:
            yield polygon.exterior_xy
            yield from polygon.holes_xy
        for line in (*self.road_dividers, *self.lane_dividers):
            yield line.xy
        for lane in self.lanes:
            if lane.centerline_xy is not None:
                yield lane.centerline_xy

    @property
    def canvas_edge(self) -> tuple[float, float]:
        """[width, height] of the map canvas in metres."""
        if self.canvas_edge_m is not None:
            return (float(self.canvas_edge_m[0]), float(self.canvas_edge_m[1]))
        return (float(math.ceil(self._extent[2] + 20.0)), float(math.ceil(self._extent[3] + 20.0)))

    def drivable_union(self) -> MultiPolygon:
        """The drivable area: the given drivable areas, else road segments and lanes unioned."""
        if self.drivable_areas:
            parts = [p.shapely() for p in self.drivable_areas]
        else:
            parts = [s.polygon.shapely() for s in self.road_segments] + [lane.polygon.shapely() for lane in self.lanes]
        union = unary_union([p.buffer(0) if not p.is_valid else p for p in parts]) if parts else MultiPolygon()
        if union.geom_type == "Polygon":
            return MultiPolygon([union])
        return MultiPolygon([g for g in getattr(union, "geoms", []) if g.geom_type == "Polygon"])


class _Builder:
    """Accumulates the layers with deterministic tokens."""

    def __init__(self, location: str):
        self.location = location
        self.nodes: list[dict] = []
        self.lines: list[dict] = []
        self.polygons: list[dict] = []

    def token(self, key: str) -> str:
        return str(uuid.uuid5(_TOKEN_NAMESPACE, f"{self.location}/{key}"))

    def add_nodes(self, xy: NDArray[np.float64], key: str) -> list[str]:
        tokens = [self.token(f"{key}/node/{i}") for i in range(len(xy))]
        self.nodes.extend({"token": t, "x": float(x), "y": float(y)} for t, (x, y) in zip(tokens, xy.tolist()))
        return tokens

    def add_polygon(self, polygon: MapPolygon | Polygon, key: str) -> str:
        if isinstance(polygon, Polygon):
            polygon = MapPolygon(np.asarray(polygon.exterior.coords), tuple(np.asarray(r.coords) for r in polygon.interiors))
        token = self.token(f"{key}/polygon")
        exterior = self.add_nodes(polygon.exterior_xy, f"{key}/exterior")
        holes = [{"node_tokens": self.add_nodes(hole, f"{key}/hole/{h}")} for h, hole in enumerate(polygon.holes_xy)]
        self.polygons.append({"token": token, "exterior_node_tokens": exterior, "holes": holes})
        return token

    def add_line(self, xy: NDArray[np.float64], key: str) -> tuple[str, list[str]]:
        token = self.token(f"{key}/line")
        nodes = self.add_nodes(xy, key)
        self.lines.append({"token": token, "node_tokens": nodes})
        return token, nodes


def _straight_arcline_paths(centerline_xy: NDArray[np.float64]) -> list[dict]:
    steps = np.diff(centerline_xy, axis=0)
    lengths = np.hypot(steps[:, 0], steps[:, 1])
    keep = lengths > 1e-9
    starts, ends, steps, lengths = centerline_xy[:-1][keep], centerline_xy[1:][keep], steps[keep], lengths[keep]
    yaws = np.arctan2(steps[:, 1], steps[:, 0])
    return [{"start_pose": [float(s[0]), float(s[1]), float(yaw)],
             "end_pose": [float(e[0]), float(e[1]), float(yaw)],
             "shape": "LSR", "radius": 999.999, "segment_length": [0.0, float(length), 0.0]}
            for s, e, yaw, length in zip(starts.tolist(), ends.tolist(), yaws.tolist(), lengths.tolist())]


def _containing_segment(shapes: list[Polygon], tokens: list[str], point_xy: tuple[float, float]) -> str:
    from shapely.geometry import Point

    point = Point(point_xy)
    for shape, token in zip(shapes, tokens):
        if shape.covers(point):
            return token
    return ""


def build_map_expansion(geometry: NuScenesMapGeometry, location: str) -> dict:
    """The map expansion v1.3 JSON object of `geometry` (all layers, deterministic tokens)."""
    if location not in LOCATIONS:
        raise ValueError(f"unknown nuScenes location {location!r} (known: {', '.join(LOCATIONS)})")
    b = _Builder(location)

    drivable_token = b.token("drivable_area/0")
    if geometry.drivable_areas:
        drivable_polygons = [b.add_polygon(p, f"drivable_area/0/{i}") for i, p in enumerate(geometry.drivable_areas)]
    else:
        drivable_polygons = [b.add_polygon(p, f"drivable_area/0/{i}") for i, p in enumerate(geometry.drivable_union().geoms)]
    drivable_area = [{"token": drivable_token, "polygon_tokens": drivable_polygons}] if drivable_polygons else []

    segment_tokens = [b.token(f"road_segment/{i}") for i in range(len(geometry.road_segments))]
    segment_shapes = [s.polygon.shapely() for s in geometry.road_segments]
    road_segment = [{"token": token, "polygon_token": b.add_polygon(s.polygon, f"road_segment/{i}"),
                     "is_intersection": bool(s.is_intersection),
                     "drivable_area_token": drivable_token if drivable_area else ""}
                    for i, (token, s) in enumerate(zip(segment_tokens, geometry.road_segments))]

    lane_tokens = [b.token(f"lane/{i}") for i in range(len(geometry.lanes))]
    lane, arcline_path_3, connectivity = [], {}, {}
    for i, (token, record) in enumerate(zip(lane_tokens, geometry.lanes)):
        lane.append({"token": token, "polygon_token": b.add_polygon(record.polygon, f"lane/{i}"),
                     "lane_type": record.lane_type, "from_edge_line_token": None, "to_edge_line_token": None,
                     "left_lane_divider_segments": [], "right_lane_divider_segments": []})
        if record.centerline_xy is not None:
            arcline_path_3[token] = _straight_arcline_paths(record.centerline_xy)
        connectivity[token] = {"incoming": [lane_tokens[j] for j in record.incoming],
                               "outgoing": [lane_tokens[j] for j in record.outgoing]}

    ped_crossing = []
    for i, p in enumerate(geometry.ped_crossings):
        centroid = p.shapely().representative_point()
        ped_crossing.append({"token": b.token(f"ped_crossing/{i}"), "polygon_token": b.add_polygon(p, f"ped_crossing/{i}"),
                             "road_segment_token": _containing_segment(segment_shapes, segment_tokens, (centroid.x, centroid.y))})
    walkway = [{"token": b.token(f"walkway/{i}"), "polygon_token": b.add_polygon(p, f"walkway/{i}")}
               for i, p in enumerate(geometry.walkways)]

    road_divider = []
    for i, line in enumerate(geometry.road_dividers):
        line_token, _ = b.add_line(line.xy, f"road_divider/{i}")
        middle = line.xy[len(line.xy) // 2]
        road_divider.append({"token": b.token(f"road_divider/{i}"), "line_token": line_token,
                             "road_segment_token": _containing_segment(segment_shapes, segment_tokens, tuple(middle))})
    lane_divider = []
    for i, line in enumerate(geometry.lane_dividers):
        line_token, nodes = b.add_line(line.xy, f"lane_divider/{i}")
        lane_divider.append({"token": b.token(f"lane_divider/{i}"), "line_token": line_token,
                             "lane_divider_segments": [{"node_token": n, "segment_type": line.segment_type} for n in nodes]})

    width, height = geometry.canvas_edge
    return {
        "version": MAP_VERSION,
        "polygon": b.polygons, "line": b.lines, "node": b.nodes,
        "drivable_area": drivable_area, "road_segment": road_segment, "road_block": [], "lane": lane,
        "ped_crossing": ped_crossing, "walkway": walkway, "stop_line": [], "carpark_area": [],
        "road_divider": road_divider, "lane_divider": lane_divider, "traffic_light": [],
        "canvas_edge": [width, height], "connectivity": connectivity, "arcline_path_3": arcline_path_3,
        "lane_connector": [],
    }


def render_semantic_prior(geometry: NuScenesMapGeometry) -> NDArray[np.uint8]:
    """Drivable-area mask over the canvas at 0.1 m/px: 255 drivable, 0 not; row 0 = top (y = h)."""
    width_m, height_m = geometry.canvas_edge
    width_px, height_px = int(round(width_m / PRIOR_RESOLUTION_M)), int(round(height_m / PRIOR_RESOLUTION_M))
    mask = np.zeros((height_px, width_px), dtype=np.uint8)
    shift = 2  # quarter-pixel vertex precision

    def to_pixels(ring_xy: NDArray[np.float64]) -> NDArray[np.int32]:
        px = ring_xy[:, 0] / PRIOR_RESOLUTION_M
        py = height_px - ring_xy[:, 1] / PRIOR_RESOLUTION_M
        return np.round(np.stack([px, py], axis=1) * (1 << shift)).astype(np.int32)

    for polygon in geometry.drivable_union().geoms:
        cv2.fillPoly(mask, [to_pixels(np.asarray(polygon.exterior.coords))], 255, lineType=cv2.LINE_8, shift=shift)
        holes = [to_pixels(np.asarray(r.coords)) for r in polygon.interiors]
        if holes:
            cv2.fillPoly(mask, holes, 0, lineType=cv2.LINE_8, shift=shift)
    return mask


def encode_map_expansion(expansion: dict) -> bytes:
    return json.dumps(expansion, allow_nan=False, separators=(",", ":")).encode()


def encode_semantic_prior(mask: NDArray[np.uint8]) -> bytes:
    ok, buffer = cv2.imencode(".png", mask, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding of the semantic prior failed")
    return buffer.tobytes()


def write_map_files(folder: Path, geometry: NuScenesMapGeometry, location: str, prior_filename: str) -> None:
    """Write `maps/expansion/<location>.json` and the prior `prior_filename` (relative) under `folder`."""
    expansion_path = folder / "maps" / "expansion" / f"{location}.json"
    expansion_path.parent.mkdir(parents=True, exist_ok=True)
    expansion_path.write_bytes(encode_map_expansion(build_map_expansion(geometry, location)))
    prior_path = folder / prior_filename
    prior_path.parent.mkdir(parents=True, exist_ok=True)
    prior_path.write_bytes(encode_semantic_prior(render_semantic_prior(geometry)))
