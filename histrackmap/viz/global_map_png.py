"""One PNG per scene of its global map (cv2): what a person looks at to judge a merge.

Dividers red, boundaries green, ped crossings blue (filled, translucent, outlined), the ego path
(from `frames.ego2global`) with its start and heading, the scene id as title, a legend and a
metre scale bar. North-up: global x to the right, global y up. The view fits the map and the
ego path with a margin; `RenderStyle` sets pixels per metre, margin and background.

With a `GmapOverlay` (histrackmap.viz.overlay) the rasterised global GT is drawn faintly beneath
and each element is styled by how G-mAP judged it at its middle threshold (matched solid, false
positive dashed and crossed, not counted grey, missed GT ringed); the footer gets a row saying so.

Layout (pixels): a title band of `HEADER_PX` rows, the map, a footer band of `FOOTER_PX` rows
(scale bar and element counts, then the legend; `overlay.LEGEND_PX` more with an overlay). The map is at least `MIN_WIDTH_PX` wide (centred if the scene is narrower).
A global point (x, y) lands at u = (x - x0_m) * ppm, v = HEADER_PX + (y1_m - y) * ppm, the
numbers `Canvas` returns.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import shapely
from numpy.typing import NDArray

from data_specs.common import poses_to_numpy
from histrackmap.fileio import atomic_write_bytes
from histrackmap.merge.geoparquet import to_shapely
from histrackmap.types import MapClass
from histrackmap.viz.overlay import LABEL_SCALE, LEGEND_PX, GmapOverlay, dashes, draw_cross, draw_gt, draw_legend_row, draw_missed, \
    middle_point

HEADER_PX = 40
FOOTER_PX = 60  # two rows: scale bar and counts, then the legend
MIN_WIDTH_PX = 560
_SHIFT = 4  # cv2 fractional bits: vertices placed to 1/16 px
_FONT = cv2.FONT_HERSHEY_SIMPLEX

# BGR colours per background: (divider, boundary, crossing, ego path, text, background)
_PALETTES = {
    "white": {"divider": (30, 30, 220), "boundary": (40, 160, 40), "crossing": (220, 90, 20),
              "ego": (70, 70, 70), "text": (20, 20, 20), "background": (255, 255, 255), "unscored": (150, 150, 150)},
    "dark": {"divider": (80, 80, 255), "boundary": (90, 220, 90), "crossing": (255, 150, 60),
             "ego": (200, 200, 200), "text": (235, 235, 235), "background": (28, 28, 28), "unscored": (120, 120, 120)},
}
_CLASS_COLOUR = {MapClass.DIVIDER: "divider", MapClass.BOUNDARY: "boundary", MapClass.PED_CROSSING: "crossing"}


@dataclass(frozen=True)
class RenderStyle:
    """How a global map is drawn."""

    pixels_per_m: float = 4.0
    margin_m: float = 10.0
    background: str = "white"  # "white" or "dark"
    line_px: int = 2
    crossing_alpha: float = 0.35  # opacity of the crossings' fill
    max_side_px: int = 8000  # pixels per metre is lowered so the map fits this

    def __post_init__(self) -> None:
        if self.background not in _PALETTES:
            raise ValueError(f"RenderStyle.background must be one of {sorted(_PALETTES)}, got {self.background!r}")
        if not (self.pixels_per_m > 0 and self.margin_m >= 0 and self.line_px >= 1 and self.max_side_px >= 100):
            raise ValueError(f"RenderStyle: bad sizes in {self}")
        if not 0.0 <= self.crossing_alpha <= 1.0:
            raise ValueError(f"RenderStyle.crossing_alpha must be in [0, 1], got {self.crossing_alpha}")


@dataclass(frozen=True)
class Canvas:
    """Where the map went: u = (x - x0_m) * pixels_per_m, v = HEADER_PX + (y1_m - y) * pixels_per_m."""

    x0_m: float
    y1_m: float
    pixels_per_m: float
    width_px: int
    height_px: int  # whole image, bands included

    def to_pixels(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.c_[(xy[:, 0] - self.x0_m) * self.pixels_per_m, HEADER_PX + (self.y1_m - xy[:, 1]) * self.pixels_per_m]


def _fit(bounds: NDArray[np.float64], style: RenderStyle, footer_px: int = FOOTER_PX) -> Canvas:
    x_min, y_min, x_max, y_max = bounds
    span_x = x_max - x_min + 2 * style.margin_m
    span_y = y_max - y_min + 2 * style.margin_m
    ppm = min(style.pixels_per_m, style.max_side_px / max(span_x, span_y, 1e-9))
    width = max(int(math.ceil(span_x * ppm)), MIN_WIDTH_PX)
    map_height = max(int(math.ceil(span_y * ppm)), 1)
    x0 = x_min - style.margin_m - (width - span_x * ppm) / 2 / ppm  # centred when padded
    return Canvas(x0_m=float(x0), y1_m=float(y_max + style.margin_m), pixels_per_m=float(ppm),
                  width_px=width, height_px=HEADER_PX + map_height + footer_px)


def _fixed(pixels: NDArray[np.float64]) -> NDArray[np.int32]:
    return np.round(pixels * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def _nice_length_m(target_m: float) -> float:
    """1, 2 or 5 times a power of ten, the largest not above `target_m`."""
    power = 10.0 ** math.floor(math.log10(max(target_m, 1e-9)))
    return max(step * power for step in (1.0, 2.0, 5.0) if step * power <= target_m)


def _draw_scale_bar(image: NDArray[np.uint8], canvas: Canvas, colour: tuple[int, int, int], y: int) -> int:
    """Bar of a round length near a fifth of the width, ticks and label at row `y`; returns its right end (px)."""
    length_m = _nice_length_m(0.2 * canvas.width_px / canvas.pixels_per_m)
    length_px = int(round(length_m * canvas.pixels_per_m))
    x0 = 12
    cv2.line(image, (x0, y), (x0 + length_px, y), colour, 3)
    for x in (x0, x0 + length_px):
        cv2.line(image, (x, y - 7), (x, y + 7), colour, 2)
    label = f"{length_m:g} m"
    cv2.putText(image, label, (x0 + length_px + 8, y + 6), _FONT, 0.55, colour, 1, cv2.LINE_AA)
    return x0 + length_px + 8 + cv2.getTextSize(label, _FONT, 0.55, 1)[0][0]


def _draw_legend(image: NDArray[np.uint8], palette: dict, y: int) -> None:
    entries = [("divider", "divider"), ("boundary", "boundary"), ("ped crossing", "crossing"), ("ego path", "ego")]
    x = 12
    for text, key in entries:
        cv2.line(image, (x, y - 4), (x + 20, y - 4), palette[key], 4)
        cv2.putText(image, text, (x + 26, y), _FONT, 0.5, palette["text"], 1, cv2.LINE_AA)
        x += cv2.getTextSize(text, _FONT, 0.5, 1)[0][0] + 44


def _write_png(image: NDArray[np.uint8], path: Path) -> Path:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"{path}: cv2 could not encode the PNG")
    return atomic_write_bytes(path, encoded.tobytes())


def render_global_map(global_map: pa.Table, frames: pa.Table, path: str | os.PathLike, *, title: str,
                      style: RenderStyle = RenderStyle(), overlay: GmapOverlay | None = None) -> Canvas:
    """Draw a scene's global map and ego path (and the G-mAP overlay) to `path` (PNG, written atomically)."""
    path = Path(path)
    palette = _PALETTES[style.background]
    geometries = to_shapely(global_map)
    class_id = global_map.column("class_id").to_numpy().astype(np.int64)
    instance_id = global_map.column("instance_id").to_numpy().astype(np.int64)
    poses = poses_to_numpy(frames.column("ego2global"))  # (0, 4, 4) without frames
    ego_xy = poses[:, :2, 3]
    parts = [shapely.bounds(geometries)] if len(geometries) else []
    if overlay is not None and len(overlay.gt_geometries):
        parts.append(shapely.bounds(overlay.gt_geometries))
    if len(ego_xy):
        parts.append(np.r_[ego_xy.min(axis=0), ego_xy.max(axis=0)][None])
    stacked = np.concatenate(parts) if parts else np.zeros((0, 4))
    stacked = stacked[np.isfinite(stacked).all(axis=1)]  # empty geometries have NaN bounds
    if len(stacked):
        bounds = np.r_[stacked[:, :2].min(axis=0), stacked[:, 2:].max(axis=0)]
    else:
        bounds = np.array([-1.0, -1.0, 1.0, 1.0])
    footer_px = FOOTER_PX + (LEGEND_PX if overlay is not None else 0)
    canvas = _fit(bounds, style, footer_px)
    image = np.empty((canvas.height_px, canvas.width_px, 3), dtype=np.uint8)
    image[:] = palette["background"]
    colours = {int(c): palette[_CLASS_COLOUR[c]] for c in MapClass}
    status = overlay.status if overlay is not None else {}
    counted = np.array([status.get(int(i), "matched") in ("matched", "false_positive") for i in instance_id], dtype=bool)
    false_positive = np.array([status.get(int(i)) == "false_positive" for i in instance_id], dtype=bool)
    if overlay is not None:
        draw_gt(image, overlay, canvas.to_pixels, _fixed, colours, palette["background"], canvas.pixels_per_m, _SHIFT)

    is_crossing = class_id == MapClass.PED_CROSSING
    if is_crossing.any():  # translucent fill, then outline (dashed for a false positive)
        overlay_image = image.copy()
        rings = {k: canvas.to_pixels(shapely.get_coordinates(geometries[k].exterior)) for k in np.flatnonzero(is_crossing)}
        cv2.fillPoly(overlay_image, [_fixed(r) for r in rings.values()], palette["crossing"], cv2.LINE_AA, _SHIFT)
        image = cv2.addWeighted(overlay_image, style.crossing_alpha, image, 1.0 - style.crossing_alpha, 0.0)
        solid = [_fixed(r) for k, r in rings.items() if not false_positive[k]]
        dashed = [_fixed(d) for k, r in rings.items() if false_positive[k] for d in dashes(r)]
        for group in (solid, dashed):
            if group:
                cv2.polylines(image, group, group is solid, palette["crossing"], style.line_px, cv2.LINE_AA, _SHIFT)
    for cls in (MapClass.BOUNDARY, MapClass.DIVIDER):  # dividers drawn over boundaries
        rows = np.flatnonzero(class_id == cls)
        pixels = {k: canvas.to_pixels(shapely.get_coordinates(geometries[k])) for k in rows}
        grey = [_fixed(p) for k, p in pixels.items() if not counted[k]]
        solid = [_fixed(p) for k, p in pixels.items() if counted[k] and not false_positive[k]]
        dashed = [_fixed(d) for k, p in pixels.items() if false_positive[k] and len(p) > 1 for d in dashes(p)]
        if grey:
            cv2.polylines(image, grey, False, palette["unscored"], 1, cv2.LINE_AA, _SHIFT)
        for group in (solid, dashed):
            if group:
                cv2.polylines(image, group, False, palette[_CLASS_COLOUR[cls]], style.line_px, cv2.LINE_AA, _SHIFT)
    if overlay is not None:
        draw_missed(image, overlay, canvas.to_pixels, colours)
        for k in np.flatnonzero(false_positive):
            draw_cross(image, canvas.to_pixels(middle_point(geometries[k])[None])[0], palette["text"])

    if len(ego_xy):
        ego_px = canvas.to_pixels(ego_xy)
        if len(ego_xy) > 1:
            cv2.polylines(image, [_fixed(ego_px)], False, palette["ego"], 2, cv2.LINE_AA, _SHIFT)
        start = tuple(int(v) for v in np.round(ego_px[0]))
        cv2.circle(image, start, 5, palette["ego"], -1, cv2.LINE_AA)
        heading = poses[-1, :2, 0]  # the ego's x axis in the global frame, at the last frame
        tip = ego_px[-1] + 18.0 * np.array([heading[0], -heading[1]]) / max(np.linalg.norm(heading), 1e-9)
        cv2.arrowedLine(image, tuple(int(v) for v in np.round(ego_px[-1])), tuple(int(v) for v in np.round(tip)),
                        palette["ego"], 2, cv2.LINE_AA, tipLength=0.45)

    cv2.rectangle(image, (0, 0), (canvas.width_px - 1, HEADER_PX - 1), palette["background"], -1)
    cv2.rectangle(image, (0, canvas.height_px - footer_px), (canvas.width_px - 1, canvas.height_px - 1),
                  palette["background"], -1)
    cv2.line(image, (0, HEADER_PX - 1), (canvas.width_px - 1, HEADER_PX - 1), palette["text"], 1)
    cv2.line(image, (0, canvas.height_px - footer_px), (canvas.width_px - 1, canvas.height_px - footer_px),
             palette["text"], 1)
    room = canvas.width_px - 24
    if overlay is not None:  # G-mAP's thresholds, right-aligned in the title band
        label = overlay.legend()
        label_px = cv2.getTextSize(label, _FONT, LABEL_SCALE, 1)[0][0]
        cv2.putText(image, label, (canvas.width_px - 12 - label_px, 26), _FONT, LABEL_SCALE, palette["text"], 1,
                    cv2.LINE_AA)
        room -= label_px + 16
    scale = 0.7  # the title shrinks (then is cut) to fit the width
    while scale > 0.4 and cv2.getTextSize(title, _FONT, scale, 1)[0][0] > room:
        scale -= 0.05
    while len(title) > 4 and cv2.getTextSize(title, _FONT, scale, 1)[0][0] > room:
        title = title[:-4] + "..."
    cv2.putText(image, title, (12, 27), _FONT, scale, palette["text"], 1, cv2.LINE_AA)
    bar_end = _draw_scale_bar(image, canvas, palette["text"], canvas.height_px - footer_px + 20)
    counts = f"dividers {int((class_id == MapClass.DIVIDER).sum())}, boundaries " \
             f"{int((class_id == MapClass.BOUNDARY).sum())}, crossings {int((class_id == MapClass.PED_CROSSING).sum())}, " \
             f"frames {len(ego_xy)}"
    size = cv2.getTextSize(counts, _FONT, 0.45, 1)[0][0]
    if bar_end + 24 + size < canvas.width_px:
        cv2.putText(image, counts, (canvas.width_px - size - 12, canvas.height_px - footer_px + 26), _FONT, 0.45,
                    palette["text"], 1, cv2.LINE_AA)
    _draw_legend(image, palette, canvas.height_px - footer_px + FOOTER_PX - 14)
    if overlay is not None:
        draw_legend_row(image, canvas.height_px - 10, palette, _FONT)
    _write_png(image, path)
    return canvas
