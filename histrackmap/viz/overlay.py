"""The G-mAP overlay of a global-map PNG: the rasterised global GT drawn faintly beneath the
predictions, and at G-mAP's middle threshold which element matched, which is a false positive and
which GT is missed (tables data_specs.global_gt and data_specs.gmap_matches).

Styles, per class colour: GT a faint band (its mask outline, widened); a matched prediction a solid
line; a false positive dashed with a dark cross at its middle; a duplicate or unscored element
(counted neither way) thin grey; a missed GT a ring in the class colour at its middle.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pyarrow as pa
import shapely
import shapely.ops
from numpy.typing import NDArray

from histrackmap.merge.geoparquet import to_shapely
from histrackmap.types import MapClass

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

GT_TINT = 0.28  # share of the class colour in the GT band (the rest is background)
GT_BAND_M = 1.2  # width of the GT band
DASH_PX = 9.0
LEGEND_PX = 22  # the extra footer row that explains the styles
LABEL_SCALE = 0.45  # the threshold label, right of the title


@dataclass(frozen=True, eq=False)
class GmapOverlay:
    """What the overlay draws, read from the evaluate stage's two tables."""

    gt_geometries: NDArray[np.object_]  # MultiLineString (lines) / MultiPolygon (crossings), global frame
    gt_class: IntArray
    gt_missed: NDArray[np.bool_]
    status: dict[int, str]  # global_map instance_id -> gmap_matches.status
    line_threshold_m: float | None
    ped_threshold_iou: float | None

    @classmethod
    def from_tables(cls, global_gt: pa.Table, matches: pa.Table) -> "GmapOverlay":
        gt_class = global_gt.column("class_id").to_numpy().astype(np.int64)
        geoms = to_shapely(global_gt)
        missed = ~pa.compute.is_valid(global_gt.column("matched_instance_id")).to_numpy(zero_copy_only=False)
        status = dict(zip(matches.column("instance_id").to_pylist(), matches.column("status").to_pylist()))
        thresholds = middle_thresholds(global_gt, matches)
        return cls(geoms, gt_class, missed.astype(bool), status, thresholds["line"], thresholds["ped"])

    def legend(self) -> str:
        parts = []
        if self.line_threshold_m is not None:
            parts.append(f"{self.line_threshold_m:g} m")
        if self.ped_threshold_iou is not None:
            parts.append(f"IoU {self.ped_threshold_iou:g}")
        return "G-mAP verdicts at " + (" / ".join(parts) or "-")


def middle_thresholds(*tables: pa.Table | None) -> dict[str, float | None]:
    """`{"line": metres, "ped": IoU}`: the threshold of the verdicts, read from the `threshold` column
    of the tables given (global_gt, gmap_matches; None skipped), the last row of a class winning."""
    thresholds: dict[str, float | None] = {"line": None, "ped": None}
    for table in tables:
        if table is None:
            continue
        for c, t in zip(table.column("class_id").to_pylist(), table.column("threshold").to_pylist()):
            thresholds["ped" if c == MapClass.PED_CROSSING else "line"] = t
    return thresholds


def tint(colour: tuple[int, int, int], background: tuple[int, int, int], share: float) -> tuple[int, int, int]:
    return tuple(int(round(share * c + (1.0 - share) * b)) for c, b in zip(colour, background))  # type: ignore[return-value]


def dashes(pixels: FloatArray, dash_px: float = DASH_PX) -> list[FloatArray]:
    """A polyline (pixels) cut into dashes of `dash_px` with gaps of the same length."""
    steps = np.linalg.norm(np.diff(pixels, axis=0), axis=1)
    along = np.r_[0.0, np.cumsum(steps)]
    if along[-1] <= dash_px:
        return [pixels]
    s = np.arange(0.0, along[-1], 1.0)
    dense = np.c_[np.interp(s, along, pixels[:, 0]), np.interp(s, along, pixels[:, 1])]
    piece = (s // dash_px).astype(np.int64)
    cuts = np.flatnonzero(np.diff(piece)) + 1
    return [p for k, p in enumerate(np.split(dense, cuts)) if k % 2 == 0 and len(p) > 1]


def middle_point(geometry: shapely.Geometry) -> FloatArray:
    """A point on the element: the middle of a line (by length); for a GT outline (which runs along
    the line and back) and a polygon, the point of it nearest its centroid."""
    if geometry.is_empty:
        return np.zeros(2)
    if geometry.geom_type == "LineString":
        return np.array(geometry.interpolate(0.5, normalized=True).coords[0])
    if geometry.geom_type in ("Polygon", "MultiPolygon"):
        return np.array(geometry.representative_point().coords[0])
    return np.array(shapely.ops.nearest_points(geometry, geometry.centroid)[0].coords[0])


def draw_gt(image: NDArray[np.uint8], overlay: GmapOverlay, to_px, fixed, colours: dict[int, tuple],  # noqa: ANN001
            background: tuple[int, int, int], pixels_per_m: float, shift: int) -> None:
    """The faint GT band beneath everything: crossings filled, lines as widened mask outlines."""
    width = max(3, int(round(GT_BAND_M * pixels_per_m)))
    for geometry, c in zip(overlay.gt_geometries, overlay.gt_class):
        colour = tint(colours[int(c)], background, GT_TINT)
        if int(c) == MapClass.PED_CROSSING:
            rings = [fixed(to_px(shapely.get_coordinates(p.exterior))) for p in geometry.geoms]
            if rings:
                cv2.fillPoly(image, rings, colour, cv2.LINE_AA, shift)
        else:
            lines = [fixed(to_px(shapely.get_coordinates(g))) for g in geometry.geoms]
            if lines:
                cv2.polylines(image, lines, False, colour, width, cv2.LINE_AA, shift)


def draw_missed(image: NDArray[np.uint8], overlay: GmapOverlay, to_px, colours: dict[int, tuple]) -> None:  # noqa: ANN001
    """A ring in the class colour on each missed GT."""
    for geometry, c, missed in zip(overlay.gt_geometries, overlay.gt_class, overlay.gt_missed):
        if missed and not geometry.is_empty:
            u, v = np.round(to_px(middle_point(geometry)[None])[0]).astype(int)
            cv2.circle(image, (int(u), int(v)), 7, colours[int(c)], 2, cv2.LINE_AA)


def draw_cross(image: NDArray[np.uint8], centre: FloatArray, colour: tuple[int, int, int], size: int = 5) -> None:
    u, v = (int(x) for x in np.round(centre))
    cv2.line(image, (u - size, v - size), (u + size, v + size), colour, 2, cv2.LINE_AA)
    cv2.line(image, (u - size, v + size), (u + size, v - size), colour, 2, cv2.LINE_AA)


def draw_legend_row(image: NDArray[np.uint8], y: int, palette: dict, font: int) -> None:
    """One footer row: a sample of each style (the threshold is said in the title band)."""
    text, grey = palette["text"], palette["unscored"]
    x = 12
    gt_colour = tint(palette["divider"], palette["background"], GT_TINT)
    samples = (("GT", "band"), ("matched", "solid"), ("false positive", "dashed"), ("missed GT", "ring"),
               ("not counted", "grey"))
    for label, kind in samples:
        if kind == "band":
            cv2.line(image, (x, y - 4), (x + 20, y - 4), gt_colour, 6)
        elif kind == "solid":
            cv2.line(image, (x, y - 4), (x + 20, y - 4), palette["divider"], 2, cv2.LINE_AA)
        elif kind == "dashed":
            cv2.line(image, (x, y - 4), (x + 7, y - 4), palette["divider"], 2, cv2.LINE_AA)
            cv2.line(image, (x + 13, y - 4), (x + 20, y - 4), palette["divider"], 2, cv2.LINE_AA)
            draw_cross(image, np.array([x + 10.0, y - 4.0]), text, 3)
        elif kind == "ring":
            cv2.circle(image, (x + 10, y - 4), 6, palette["divider"], 2, cv2.LINE_AA)
        else:
            cv2.line(image, (x, y - 4), (x + 20, y - 4), grey, 1, cv2.LINE_AA)
        cv2.putText(image, label, (x + 26, y), font, 0.45, text, 1, cv2.LINE_AA)
        x += cv2.getTextSize(label, font, 0.45, 1)[0][0] + 38
