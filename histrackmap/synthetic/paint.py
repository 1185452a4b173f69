"""What the ground looks like from above: surfaces and paint strokes of a vector map.

A `PaintMap` is a list of filled areas (grass is the background; sidewalks, asphalt, crosswalk
stripes, stop lines and lane paint on top, in that order) in the global frame. It is built from the
synthetic `World` or from any AV2 `ArgoverseStaticMap` (lane mark types give the paint), and
`paint_window` rasterises it into a BEV texture window with sub-pixel anti-aliased fills.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import shapely
from shapely.geometry import Polygon

from histrackmap.geometry import exact
from histrackmap.synthetic.elements import FloatArray, MarkType
from histrackmap.synthetic.paths import arc_lengths

SIDEWALK_M = 3.0
CURB_M = 0.25
LINE_M = 0.15
DOUBLE_LINE_M = 0.12
DOUBLE_GAP_M = 0.12  # between the two lines of a double line
DASH_M, GAP_M = 3.0, 6.0
STRIPE_M, STRIPE_GAP_M = 0.6, 0.6
STOP_LINE_M = 0.4

# drawing order: later layers cover earlier ones
LAYERS = ("sidewalk", "asphalt", "curb", "crosswalk", "white", "yellow")


@dataclass(frozen=True, eq=False)
class PaintMap:
    """Rings to fill per layer; every entry is a list of rings (exterior + holes, even-odd fill)."""

    areas: dict[str, list[list[FloatArray]]]

    def bounds(self) -> tuple[float, float, float, float]:
        rings = [r for shapes in self.areas.values() for shape in shapes for r in shape]
        stacked = np.concatenate(rings, axis=0)
        return (float(stacked[:, 0].min()), float(stacked[:, 1].min()), float(stacked[:, 0].max()), float(stacked[:, 1].max()))


def sub_polyline(points: FloatArray, u0: float, u1: float, arc: FloatArray | None = None) -> FloatArray:
    """The part of a polyline between arc lengths u0 < u1 (interpolated ends)."""
    arc = arc_lengths(points) if arc is None else arc
    inner = (arc > u0) & (arc < u1)
    ends = [np.array([np.interp(u, arc, points[:, 0]), np.interp(u, arc, points[:, 1])]) for u in (u0, u1)]
    return np.concatenate([ends[0][None], points[inner], ends[1][None]], axis=0)


def ribbon(points: FloatArray, width_m: float, offset_m: float = 0.0) -> FloatArray:
    """Polygon of a stroke of `width_m` along a polyline, shifted `offset_m` to its left."""
    seg = np.diff(points, axis=0)
    seg = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-9)
    tangent = np.concatenate([seg[:1], seg[:-1] + seg[1:], seg[-1:]], axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    left = points + normal * (offset_m + width_m / 2.0)
    right = points + normal * (offset_m - width_m / 2.0)
    return np.concatenate([left, right[::-1]], axis=0)


def mark_strokes(points: FloatArray, mark: MarkType, intervals: FloatArray | None = None) -> tuple[str, list[FloatArray]]:
    """(layer, stroke polygons) of one painted line; `intervals` are the painted arc lengths.

    Without `intervals` the pattern starts at the line's start (dashes 3 m on, 6 m off).
    """
    if mark == MarkType.NONE or len(points) < 2:
        return "white", []
    arc = arc_lengths(points)
    if intervals is None:
        if mark in (MarkType.DASHED_WHITE, MarkType.DASHED_YELLOW):
            starts = np.arange(0.0, arc[-1], DASH_M + GAP_M)
            intervals = np.stack([starts, np.minimum(starts + DASH_M, arc[-1])], axis=1)
        else:
            intervals = np.array([[0.0, arc[-1]]])
    layer = "yellow" if "YELLOW" in mark.value else "white"
    strokes = []
    for u0, u1 in np.asarray(intervals).reshape(-1, 2):
        if u1 - u0 < 0.05:
            continue
        piece = sub_polyline(points, float(u0), float(u1), arc)
        if mark == MarkType.DOUBLE_SOLID_YELLOW:
            shift = (DOUBLE_LINE_M + DOUBLE_GAP_M) / 2.0
            strokes += [ribbon(piece, DOUBLE_LINE_M, shift), ribbon(piece, DOUBLE_LINE_M, -shift)]
        else:
            strokes.append(ribbon(piece, LINE_M))
    return layer, strokes


def crosswalk_stripes(edge1: FloatArray, edge2: FloatArray) -> list[FloatArray]:
    """Zebra stripes (quads) across a crossing whose long sides are edge1 and edge2."""
    length = float(exact.norm(edge1[1] - edge1[0]))
    period = STRIPE_M + STRIPE_GAP_M
    count = max(1, int((length - STRIPE_GAP_M) // period))
    margin = (length - count * period + STRIPE_GAP_M) / 2.0
    t0 = (margin + np.arange(count) * period) / length
    t1 = t0 + STRIPE_M / length
    a = edge1[0] + np.outer(t0, edge1[1] - edge1[0])
    b = edge1[0] + np.outer(t1, edge1[1] - edge1[0])
    c = edge2[0] + np.outer(t1, edge2[1] - edge2[0])
    d = edge2[0] + np.outer(t0, edge2[1] - edge2[0])
    return [np.stack(quad) for quad in zip(a, b, c, d)]


def _shape_rings(geometry) -> list[list[FloatArray]]:  # noqa: ANN001 - shapely (Multi)Polygon
    polygons = [geometry] if geometry.geom_type == "Polygon" else [g for g in getattr(geometry, "geoms", []) if g.geom_type == "Polygon"]
    return [[np.asarray(p.exterior.coords)[:, :2]] + [np.asarray(r.coords)[:, :2] for r in p.interiors] for p in polygons]


def _surface_layers(drivable, sidewalk_m: float) -> dict[str, list[list[FloatArray]]]:  # noqa: ANN001
    sidewalk = drivable.buffer(sidewalk_m, quad_segs=4)
    curbs = drivable.boundary.buffer(CURB_M / 2.0, quad_segs=2, cap_style="flat")
    return {"sidewalk": _shape_rings(sidewalk), "asphalt": _shape_rings(drivable), "curb": _shape_rings(curbs)}


def paint_map_from_world(world) -> PaintMap:  # noqa: ANN001 - histrackmap.synthetic.world.World
    areas: dict[str, list[list[FloatArray]]] = {name: [] for name in LAYERS}
    areas.update(_surface_layers(world.drivable_area, world.config.sidewalk_width_m))
    for crosswalk in world.crosswalks:
        areas["crosswalk"] += [[q] for q in crosswalk_stripes(crosswalk.edge1, crosswalk.edge2)]
    for stop in world.stop_lines:
        areas["white"].append([ribbon(stop.points, STOP_LINE_M)])
    for divider in world.dividers:
        layer, strokes = mark_strokes(divider.points, divider.mark, divider.paint_intervals_s)
        areas[layer] += [[s] for s in strokes]
    return PaintMap(areas)


def paint_map_from_av2(static_map) -> PaintMap:  # noqa: ANN001 - av2.map.map_api.ArgoverseStaticMap
    """Paint of a real AV2 log map: drivable areas, lane marks by type, zebra crossings."""
    areas: dict[str, list[list[FloatArray]]] = {name: [] for name in LAYERS}
    drivable = shapely.union_all([Polygon(area.xyz[:, :2]).buffer(0) for area in static_map.vector_drivable_areas.values()])
    areas.update(_surface_layers(drivable, SIDEWALK_M))
    for crossing in static_map.vector_pedestrian_crossings.values():
        areas["crosswalk"] += [[q] for q in crosswalk_stripes(crossing.edge1.xyz[:, :2], crossing.edge2.xyz[:, :2])]
    for lane in static_map.vector_lane_segments.values():
        for boundary, mark in ((lane.left_lane_boundary, lane.left_mark_type), (lane.right_lane_boundary, lane.right_mark_type)):
            try:
                ours = MarkType(mark.value)
            except ValueError:  # other AV2 types: paint them by colour and pattern
                value = mark.value
                ours = (MarkType.NONE if value in ("NONE", "UNKNOWN") else
                        MarkType.DASHED_YELLOW if "YELLOW" in value and "DASH" in value else
                        MarkType.SOLID_YELLOW if "YELLOW" in value else
                        MarkType.DASHED_WHITE if "DASH" in value else MarkType.SOLID_WHITE)
            layer, strokes = mark_strokes(boundary.xyz[:, :2], ours)
            areas[layer] += [[s] for s in strokes]
    return PaintMap(areas)


STROKE_LAYERS = ("curb", "crosswalk", "white", "yellow")


class TilePainter:
    """Paints square texture tiles of a `PaintMap` at `res_m` per texel.

    Per-layer bounding boxes are kept as arrays so a tile only touches the shapes overlapping it.
    OpenCV's polygon fill covers every pixel a shape touches (about one pixel wider than the shape),
    so stroke shapes are shrunk by half a drawing pixel; with `supersample` > 1 a tile is drawn that
    many times finer and area-averaged down, which keeps strokes thinner than a texel at their true
    coverage (a 15 cm line on 25 cm texels is a faint line, not a broken or doubled one).
    """

    def __init__(self, paint: PaintMap, colors: dict[str, tuple[int, int, int]], background: tuple[int, int, int],
                 res_m: float, supersample: int = 1):
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.colors, self.background, self.res_m, self.supersample = colors, background, res_m, supersample
        shrink = 0.5 * res_m / supersample
        self.layers = []
        for layer in LAYERS:
            shapes = paint.areas.get(layer, [])
            if layer in STROKE_LAYERS and shapes:
                polygons = [Polygon(rings[0], rings[1:]) for rings in shapes]
                polygons = [p if p.is_valid else p.buffer(0) for p in polygons]
                shrunk = shapely.get_parts(shapely.buffer(polygons, -shrink, join_style="mitre"))
                shapes = [rings for p in shrunk if p.geom_type == "Polygon" and not p.is_empty for rings in _shape_rings(p)]
            if not shapes:
                continue
            boxes = np.array([[*np.min(rings[0], axis=0), *np.max(rings[0], axis=0)] for rings in shapes])
            self.layers.append((layer, shapes, boxes))

    def paint(self, origin_xy: FloatArray, size_px: int) -> np.ndarray:
        """RGB uint8 tile of `size_px` squared; pixel (row, col) covers global
        (origin_x + col * res, origin_y - row * res), i.e. row 0 is the northern edge."""
        ss = self.supersample
        draw_px, draw_res = size_px * ss, self.res_m / ss
        image = np.empty((draw_px, draw_px, 3), dtype=np.uint8)
        for channel, value in enumerate(self.background):  # per channel: 10x faster than broadcasting a tuple
            image[..., channel] = value
        # pixel centres: texel (r, c) is centred on origin + (c, -r) * res, its sub-pixels around it
        x0 = float(origin_xy[0]) - 0.5 * self.res_m + 0.5 * draw_res
        y0 = float(origin_xy[1]) + 0.5 * self.res_m - 0.5 * draw_res
        extent = size_px * self.res_m
        lo_x, hi_x, lo_y, hi_y = x0 - 1.0, x0 + extent + 1.0, y0 - extent - 1.0, y0 + 1.0
        scale = 16.0 / draw_res
        for layer, shapes, boxes in self.layers:
            hits = np.flatnonzero((boxes[:, 2] >= lo_x) & (boxes[:, 0] <= hi_x) & (boxes[:, 3] >= lo_y) & (boxes[:, 1] <= hi_y))
            for index in hits:
                polygons = [np.round(np.stack([(ring[:, 0] - x0) * scale, (y0 - ring[:, 1]) * scale], axis=1)).astype(np.int32)
                            for ring in shapes[index]]
                # one call per shape: its holes stay holes (even-odd fill)
                cv2.fillPoly(image, polygons, self.colors[layer], lineType=cv2.LINE_AA, shift=4)
        if ss > 1:
            image = cv2.resize(image, (size_px, size_px), interpolation=cv2.INTER_AREA)
        return image


def paint_window(paint: PaintMap, origin_xy: FloatArray, size_px: int, res_m: float,
                 colors: dict[str, tuple[int, int, int]], background: tuple[int, int, int], supersample: int = 1) -> np.ndarray:
    """One texture window (see `TilePainter.paint`)."""
    return TilePainter(paint, colors, background, res_m, supersample).paint(origin_xy, size_px)
