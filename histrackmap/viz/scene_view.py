"""A scene's map as compact JSON for the report page (histrackmap.viz.report_page): the global map
(GeoParquet rows), the rasterised global GT outlines, the G-mAP outcome of each and the ego path.

Coordinates are whole centimetres relative to `origin` (the scene's lower-left corner, metres),
delta-encoded: a path [x0, y0, x1, y1, ...] is stored as [x0, y0, x1 - x0, y1 - y0, ...], which
keeps a 40-frame scene to a few tens of kilobytes. Keys:

    v       format version (1)
    origin  [x, y] metres; size [w, h] centimetres
    thr     {"line": metres, "ped": IoU}: G-mAP's middle thresholds (null without GT matching)
    ego     the ego path (delta cm)
    pred    one per global-map element: i instance_id, c class_id, s score, n n_frames,
            f [first_frame, last_frame], st status (m matched, f false positive, d duplicate,
            u unscored, "" unknown), g matched GT track ids, p the path (delta cm; a crossing's
            exterior ring), d the smallest directed cost to a GT in metres (lines) or the best
            IoU with one (crossings), absent when none is near, mk (false positives) the point
            its cross is drawn at
    gt      one per global GT track: i gt_track_id, c class_id, n n_frames, f [first, last],
            m matched instance_id or null, p list of paths (outline rings), mk (missed) the point
            its ring is drawn at
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import shapely
from numpy.typing import NDArray

from data_specs.common import poses_to_numpy
from histrackmap.merge.geoparquet import to_shapely
from histrackmap.types import MapClass
from histrackmap.viz.overlay import middle_point, middle_thresholds

VERSION = 1
_STATUS = {"matched": "m", "false_positive": "f", "duplicate": "d", "unscored": "u"}


def encode_path(xy: NDArray[np.float64], origin: NDArray[np.float64]) -> list[int]:
    """Delta-encoded whole centimetres relative to `origin`, flattened x, y."""
    if len(xy) == 0:
        return []
    cm = np.round((np.asarray(xy, dtype=np.float64).reshape(-1, 2) - origin) * 100.0).astype(np.int64)
    return np.r_[cm[:1], np.diff(cm, axis=0)].reshape(-1).tolist()


def decode_path(values: list[int], origin: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of `encode_path` (to the centimetre)."""
    deltas = np.asarray(values, dtype=np.int64).reshape(-1, 2)
    return np.cumsum(deltas, axis=0) / 100.0 + origin


def _outer_coords(geometry: shapely.Geometry) -> NDArray[np.float64]:
    if geometry.is_empty:
        return np.zeros((0, 2))
    if geometry.geom_type == "Polygon":
        return shapely.get_coordinates(geometry.exterior)
    return shapely.get_coordinates(geometry)


def scene_view(global_map: pa.Table, frames: pa.Table, global_gt: pa.Table | None, matches: pa.Table | None,
               *, dataset: str, scene_id: str) -> dict:
    """The scene's JSON document (see the module docstring)."""
    geometries = to_shapely(global_map)
    ego_xy = poses_to_numpy(frames.column("ego2global"))[:, :2, 3]
    gt_geoms = to_shapely(global_gt) if global_gt is not None else np.empty(0, dtype=object)
    parts = [shapely.bounds(g) for g in (geometries, gt_geoms) if len(g)]
    if len(ego_xy):
        parts.append(np.r_[ego_xy.min(axis=0), ego_xy.max(axis=0)][None])
    stacked = np.concatenate(parts) if parts else np.zeros((0, 4))
    stacked = stacked[np.isfinite(stacked).all(axis=1)]
    low = np.floor(stacked[:, :2].min(axis=0)) if len(stacked) else np.zeros(2)
    high = np.ceil(stacked[:, 2:].max(axis=0)) if len(stacked) else np.ones(2)
    by_instance = {}
    if matches is not None:
        for row in matches.select(["instance_id", "status", "matched_gt_track_ids", "nearest_gt_m", "best_iou"]).to_pylist():
            near = row["best_iou"] if row["best_iou"] is not None else row["nearest_gt_m"]
            by_instance[row["instance_id"]] = (_STATUS[row["status"]], row["matched_gt_track_ids"], near)
    columns = global_map.select(["instance_id", "class_id", "score", "n_frames", "first_frame", "last_frame"]).to_pydict()
    pred = []
    for k, geometry in enumerate(geometries):
        instance = columns["instance_id"][k]
        status, matched, near = by_instance.get(instance, ("", [], None))
        entry = {"i": instance, "c": columns["class_id"][k], "s": round(float(columns["score"][k]), 3),
                 "n": columns["n_frames"][k], "f": [columns["first_frame"][k], columns["last_frame"][k]],
                 "st": status, "g": matched, "p": encode_path(_outer_coords(geometry), low)}
        if near is not None:
            entry["d"] = round(float(near), 3)
        if status == "f":
            entry["mk"] = encode_path(middle_point(geometry)[None], low)
        pred.append(entry)
    gt = []
    if global_gt is not None:
        rows = global_gt.select(["gt_track_id", "class_id", "n_frames", "first_frame", "last_frame", "threshold",
                                 "matched_instance_id"]).to_pylist()
        for row, geometry in zip(rows, gt_geoms):
            rings = ([shapely.get_coordinates(p.exterior) for p in geometry.geoms] if row["class_id"] == MapClass.PED_CROSSING
                     else [shapely.get_coordinates(g) for g in geometry.geoms])
            entry = {"i": row["gt_track_id"], "c": row["class_id"], "n": row["n_frames"],
                     "f": [row["first_frame"], row["last_frame"]], "m": row["matched_instance_id"],
                     "p": [encode_path(r, low) for r in rings]}
            if row["matched_instance_id"] is None:
                entry["mk"] = encode_path(middle_point(geometry)[None], low)
            gt.append(entry)
    thresholds = middle_thresholds(global_gt, matches)
    return {"v": VERSION, "dataset": dataset, "scene": scene_id, "origin": [float(low[0]), float(low[1])],
            "size": [int(round((high[0] - low[0]) * 100)), int(round((high[1] - low[1]) * 100))],
            "thr": thresholds, "ego": encode_path(ego_xy, low), "pred": pred, "gt": gt}
