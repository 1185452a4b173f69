"""One PNG per city map (cv2): the fused elements over the city GT and the scenes' paths.

North-up (x right, y up). Beneath: the driven area, tinted by how many scenes drove each place in
the buckets the metrics break down by (`histrackmap.city.region.DRIVE_BUCKETS`: 1, 2-3, 4+;
`DRIVE_TINTS`, light to dark), and the city GT in light grey; above: the fused map (dividers red,
boundaries green, crossings blue), lines thicker the more scenes observed them; the scenes' paths
thin and dark. The scale adapts so the image is at most `MAX_SIDE_PX` on its longer side (a city
can be kilometres). A title band on top; a footer with a metre scale bar and the legend (element
and path styles, the drive-count tints), wrapped onto as many rows as the width needs; text, bands
and rows grow by `ui_scale` with the width.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.city.gt import CityGT
from histrackmap.city.region import DRIVE_BUCKETS
from histrackmap.city.state import CityMap
from histrackmap.fileio import atomic_write_bytes
from histrackmap.types import MapClass
from histrackmap.viz.global_map_png import _nice_length_m  # the scene PNG's round scale-bar length

MAX_SIDE_PX = 3000
MAX_PPM = 4.0
MIN_WIDTH_PX = 480  # narrower cities are centred on a canvas this wide (room for the legend)
MARGIN_M = 10.0
HEADER_PX = 40
ROW_PX = 26  # one footer row: the scale bar, then the legend rows
_SHIFT = 4
_COLOURS = {MapClass.DIVIDER: (30, 30, 220), MapClass.BOUNDARY: (40, 160, 40), MapClass.PED_CROSSING: (220, 90, 20)}
GT_COLOUR = (190, 190, 190)
PATH_COLOUR = (90, 90, 90)
TEXT_COLOUR = (20, 20, 20)
DRIVE_TINTS = ((205, 240, 250), (140, 210, 245), (70, 165, 230))  # BGR per drive bucket: 1, 2-3, 4+
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TEXT_SCALE = 0.45


def _legend_items() -> list[tuple[str, str, tuple[int, int, int]]]:
    """(label, kind, colour) in legend order: kind "line", "thin", "band" (GT) or "fill" (a tint)."""
    items = [("divider", "line", _COLOURS[MapClass.DIVIDER]), ("boundary", "line", _COLOURS[MapClass.BOUNDARY]),
             ("ped crossing", "line", _COLOURS[MapClass.PED_CROSSING]), ("city GT", "band", GT_COLOUR),
             ("scene path", "thin", PATH_COLOUR)]
    items += [(f"driven {name} time{'s' if high > 1 else ''}", "fill", tint)
              for (name, _, high), tint in zip(DRIVE_BUCKETS, DRIVE_TINTS)]
    return items


def ui_scale(width_px: int) -> int:
    """Text, legend and bands grow with the image (1 up to 1200 px wide, 2 up to 2400, ...), so that
    they stay readable when a kilometres-wide city is viewed whole."""
    return max(1, int(np.ceil(width_px / 1200)))


def _item_width(label: str, ui: int) -> int:
    return ui * 26 + cv2.getTextSize(label, _FONT, _TEXT_SCALE * ui, ui)[0][0] + ui * 18


def _legend_rows(width_px: int, ui: int) -> list[list[tuple[str, str, tuple[int, int, int]]]]:
    rows: list[list] = [[]]
    used = 12 * ui
    for item in _legend_items():
        if rows[-1] and used + _item_width(item[0], ui) > width_px:
            rows.append([])
            used = 12 * ui
        rows[-1].append(item)
        used += _item_width(item[0], ui)
    return rows


def _draw_legend(image: NDArray[np.uint8], rows: list[list], y0: int, ui: int) -> None:
    for r, row in enumerate(rows):
        y, x = y0 + r * ROW_PX * ui, 12 * ui
        for label, kind, colour in row:
            if kind == "fill":
                cv2.rectangle(image, (x, y - 12 * ui), (x + 20 * ui, y + 2 * ui), colour, -1)
                cv2.rectangle(image, (x, y - 12 * ui), (x + 20 * ui, y + 2 * ui), (150, 150, 150), ui)
            else:
                thickness = {"line": 3, "thin": 1, "band": 5}[kind] * ui
                cv2.line(image, (x, y - 5 * ui), (x + 20 * ui, y - 5 * ui), colour, thickness, cv2.LINE_AA)
            cv2.putText(image, label, (x + 26 * ui, y), _FONT, _TEXT_SCALE * ui, TEXT_COLOUR, ui, cv2.LINE_AA)
            x += _item_width(label, ui)


def scale_bar_m(width_px: int, ppm: float) -> float:
    """The scale bar's length: a round number of metres near a fifth of the width."""
    return _nice_length_m(0.2 * width_px / ppm)


def _draw_scale_bar(image: NDArray[np.uint8], ppm: float, y: int, ui: int) -> None:
    """The bar from x = 12 ui px, with ticks at both ends and its length in metres (km from 1000 m)."""
    length_m = scale_bar_m(image.shape[1], ppm)
    x0, x1 = 12 * ui, 12 * ui + int(round(length_m * ppm))
    cv2.line(image, (x0, y), (x1, y), TEXT_COLOUR, 3 * ui)
    for x in (x0, x1):
        cv2.line(image, (x, y - 6 * ui), (x, y + 6 * ui), TEXT_COLOUR, 2 * ui)
    label = f"{length_m:g} m" if length_m < 1000 else f"{length_m / 1000:g} km"
    cv2.putText(image, label, (x1 + 8 * ui, y + 5 * ui), _FONT, 0.5 * ui, TEXT_COLOUR, ui, cv2.LINE_AA)


def drive_bucket_index(counts: NDArray[np.int64]) -> NDArray[np.int64]:
    """The index in DRIVE_BUCKETS of each drive count (-1 for 0: never driven)."""
    out = np.full(counts.shape, -1, dtype=np.int64)
    for k, (_, low, high) in enumerate(DRIVE_BUCKETS):
        out[(counts >= low) & (counts <= high)] = k
    return out


def render_city(city: CityMap, gt: CityGT | None, path: str | os.PathLike, *, title: str) -> Path:
    """Draw the city map into `path` (PNG, written atomically)."""
    geoms = [e.geometry() for e in city.elements] + [s.area for s in city.scenes]
    geoms += [e.geometry for e in gt.elements] if gt is not None else []
    bounds = shapely.bounds(shapely.union_all(np.array(geoms, dtype=object))) if geoms else np.array([0, 0, 1, 1.0])
    x0, y0, x1, y1 = bounds[0] - MARGIN_M, bounds[1] - MARGIN_M, bounds[2] + MARGIN_M, bounds[3] + MARGIN_M
    ppm = min(MAX_PPM, MAX_SIDE_PX / max(x1 - x0, y1 - y0, 1.0))
    map_width = int(np.ceil((x1 - x0) * ppm))
    width = max(map_width, MIN_WIDTH_PX)
    x0 -= (width - map_width) / 2 / ppm  # a narrow city is centred
    ui = ui_scale(width)
    legend = _legend_rows(width, ui)
    header = HEADER_PX * ui
    map_height = int(np.ceil((y1 - y0) * ppm))
    footer = ROW_PX * ui * (1 + len(legend)) + 8 * ui
    height = header + map_height + footer
    image = np.full((height, width, 3), 255, dtype=np.uint8)

    def px(xy: np.ndarray) -> np.ndarray:
        u = (xy[:, 0] - x0) * ppm
        v = header + (y1 - xy[:, 1]) * ppm
        return np.round(np.stack([u, v], axis=1) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)

    counts = np.zeros((height, width), dtype=np.int64)
    for scene in city.scenes:
        layer = np.zeros((height, width), dtype=np.uint8)
        for part in shapely.get_parts(scene.area):
            rings = [shapely.get_coordinates(part.exterior)] + [shapely.get_coordinates(r) for r in part.interiors]
            cv2.fillPoly(layer, [px(ring) for ring in rings], 1, shift=_SHIFT)
        counts += layer
    bucket = drive_bucket_index(counts)
    for k, tint in enumerate(DRIVE_TINTS):
        image[bucket == k] = tint
    if gt is not None:
        for element in gt.elements:
            for part in shapely.get_parts(element.geometry):
                ring = part.exterior if element.class_id == MapClass.PED_CROSSING else part
                cv2.polylines(image, [px(shapely.get_coordinates(ring))], False, GT_COLOUR, 3, cv2.LINE_AA, _SHIFT)
    for scene in city.scenes:
        if len(scene.path) > 1:
            cv2.polylines(image, [px(scene.path)], False, PATH_COLOUR, ui, cv2.LINE_AA, _SHIFT)
    for element in city.elements:
        colour = _COLOURS[MapClass(element.class_id)]
        thickness = int(min(1 + element.n_observed // 2, 4))
        cv2.polylines(image, [px(element.xy)], element.is_crossing, colour, thickness, cv2.LINE_AA, _SHIFT)
    image[:header] = 255  # the title band and the footer are drawn on white
    image[header + map_height:] = 255
    cv2.line(image, (0, header + map_height), (width, header + map_height), (200, 200, 200), ui)
    n = [sum(e.class_id == c for e in city.elements) for c in MapClass]
    text = f"{title}: {len(city.scenes)} scenes, {n[1]} dividers, {n[2]} boundaries, {n[0]} crossings"
    cv2.putText(image, text, (8 * ui, 26 * ui), _FONT, 0.5 * ui, TEXT_COLOUR, ui, cv2.LINE_AA)
    _draw_scale_bar(image, ppm, header + map_height + (ROW_PX - 6) * ui, ui)
    _draw_legend(image, legend, header + map_height + (2 * ROW_PX - 4) * ui, ui)
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    return atomic_write_bytes(Path(path), data.tobytes())
