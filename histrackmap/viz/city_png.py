"""One PNG per city map (cv2): the fused elements over the city GT and the scenes' paths.

North-up (x right, y up). Beneath: each scene's driven area, shaded darker the more scenes drove
a place, and the city GT in light grey; above: the fused map (dividers red, boundaries green,
crossings blue), lines thicker the more scenes observed them; the scenes' paths thin and dark. The
scale adapts so the image is at most `MAX_SIDE_PX` on its longer side (a city can be kilometres).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import shapely

from histrackmap.city.gt import CityGT
from histrackmap.city.state import CityMap
from histrackmap.fileio import atomic_write_bytes
from histrackmap.types import MapClass

MAX_SIDE_PX = 3000
MAX_PPM = 4.0
MARGIN_M = 10.0
HEADER_PX = 40
_SHIFT = 4
_COLOURS = {MapClass.DIVIDER: (30, 30, 220), MapClass.BOUNDARY: (40, 160, 40), MapClass.PED_CROSSING: (220, 90, 20)}
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def render_city(city: CityMap, gt: CityGT | None, path: str | os.PathLike, *, title: str) -> Path:
    """Draw the city map into `path` (PNG, written atomically)."""
    geoms = [e.geometry() for e in city.elements] + [s.area for s in city.scenes]
    geoms += [e.geometry for e in gt.elements] if gt is not None else []
    bounds = shapely.bounds(shapely.union_all(np.array(geoms, dtype=object))) if geoms else np.array([0, 0, 1, 1.0])
    x0, y0, x1, y1 = bounds[0] - MARGIN_M, bounds[1] - MARGIN_M, bounds[2] + MARGIN_M, bounds[3] + MARGIN_M
    ppm = min(MAX_PPM, MAX_SIDE_PX / max(x1 - x0, y1 - y0, 1.0))
    width, height = int(np.ceil((x1 - x0) * ppm)), int(np.ceil((y1 - y0) * ppm)) + HEADER_PX
    image = np.full((height, width), 255, dtype=np.uint8)[..., None].repeat(3, axis=2)

    def px(xy: np.ndarray) -> np.ndarray:
        u = (xy[:, 0] - x0) * ppm
        v = HEADER_PX + (y1 - xy[:, 1]) * ppm
        return np.round(np.stack([u, v], axis=1) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)

    shade = np.zeros((height, width), dtype=np.uint8)
    for scene in city.scenes:
        layer = np.zeros_like(shade)
        for part in shapely.get_parts(scene.area):
            cv2.fillPoly(layer, [px(shapely.get_coordinates(part.exterior))], 1, shift=_SHIFT)
        shade += layer
    image -= (np.minimum(shade, 6) * 6).astype(np.uint8)[..., None]
    if gt is not None:
        for element in gt.elements:
            for part in shapely.get_parts(element.geometry):
                ring = part.exterior if element.class_id == MapClass.PED_CROSSING else part
                cv2.polylines(image, [px(shapely.get_coordinates(ring))], False, (190, 190, 190), 3, cv2.LINE_AA, _SHIFT)
    for scene in city.scenes:
        if len(scene.path) > 1:
            cv2.polylines(image, [px(scene.path)], False, (90, 90, 90), 1, cv2.LINE_AA, _SHIFT)
    for element in city.elements:
        colour = _COLOURS[MapClass(element.class_id)]
        thickness = int(min(1 + element.n_observed // 2, 4))
        cv2.polylines(image, [px(element.xy)], element.is_crossing, colour, thickness, cv2.LINE_AA, _SHIFT)
    counts = [sum(e.class_id == c for e in city.elements) for c in MapClass]
    text = (f"{title}: {len(city.scenes)} scenes, {counts[1]} dividers, {counts[2]} boundaries, "
            f"{counts[0]} crossings; 1 px = {1 / ppm:.2f} m")
    cv2.putText(image, text, (8, 26), _FONT, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    return atomic_write_bytes(Path(path), data.tobytes())
