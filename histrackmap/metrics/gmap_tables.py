"""A scene's G-mAP matching as two tables (data_specs.global_gt, data_specs.gmap_matches): the
rasterised global GT as vector outlines, and each global-map element's outcome, both at G-mAP's
middle threshold. They are what the overlays of the PNG and the report page draw.

The middle threshold is `thresholds[len // 2]`: 0.75 m for dividers and boundaries (of 0.25, 0.5,
0.75, 1.0) and IoU 0.65 for ped crossings (of 0.50 .. 0.75).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import shapely

import data_specs.global_gt as global_gt_spec
import data_specs.gmap_matches as gmap_matches_spec
from histrackmap.metrics.gmap import ClassMatch, GmapMatch
from histrackmap.metrics.raster_global import mask_outlines
from histrackmap.types import MapClass


def middle_threshold_index(thresholds: tuple[float, ...]) -> int:
    return len(thresholds) // 2


def _gt_geometry(match: ClassMatch, j: int, filled: bool) -> shapely.Geometry:
    shapes = mask_outlines(match.gt.masks[j], filled=filled)
    if filled:
        polygons = [shapely.Polygon(s[0], [h for h in s[1:] if len(h) >= 3]) for s in shapes if len(s[0]) >= 3]
        return shapely.MultiPolygon(polygons)
    rings = [np.vstack([s[0], s[0][:1]]) for s in shapes]  # closed; a 1-point outline becomes a 2-point line
    return shapely.MultiLineString(rings)


def _statuses(match: ClassMatch, t: int, *, lines: bool) -> list[str]:
    """Each prediction's outcome at threshold column `t` (see data_specs.gmap_matches)."""
    statuses = np.where(match.tp[:, t] > 0, "matched", np.where(match.fp[:, t] > 0, "false_positive", "unscored"))
    if lines:  # near GT (within the threshold) that others covered first
        statuses = np.where((statuses == "unscored") & (match.nearest <= match.thresholds[t]), "duplicate", statuses)
    return [str(s) for s in statuses]


def gmap_tables(match: GmapMatch, dataset: str, scene_id: str) -> tuple[pa.Table, pa.Table]:
    """(global_gt, gmap_matches) of one scene's matching."""
    gt_rows: dict[str, list] = {name: [] for name in global_gt_spec.SCHEMA.names}
    pred_rows: dict[str, list] = {name: [] for name in gmap_matches_spec.SCHEMA.names}
    for c in MapClass:
        part = match.classes[int(c)]
        t = middle_threshold_index(part.thresholds)
        threshold = float(part.thresholds[t])
        owner = part.owner[t]
        ids = part.pred.instance_ids
        filled = c == MapClass.PED_CROSSING
        for j, track in enumerate(part.gt.track_ids):
            gt_rows["dataset"].append(dataset)
            gt_rows["scene_id"].append(scene_id)
            gt_rows["gt_track_id"].append(int(track))
            gt_rows["class_id"].append(int(c))
            gt_rows["n_frames"].append(int(part.gt.n_frames[j]))
            gt_rows["first_frame"].append(int(part.gt.first_frame[j]))
            gt_rows["last_frame"].append(int(part.gt.last_frame[j]))
            gt_rows["area_px"].append(part.gt.masks[j].area_px)
            gt_rows["threshold"].append(threshold)
            gt_rows["matched_instance_id"].append(int(ids[owner[j]]) if owner[j] >= 0 else None)
            gt_rows["geometry"].append(shapely.to_wkb(_gt_geometry(part, j, filled)))
        statuses = _statuses(part, t, lines=not filled)
        for i, instance in enumerate(ids):
            pred_rows["dataset"].append(dataset)
            pred_rows["scene_id"].append(scene_id)
            pred_rows["instance_id"].append(int(instance))
            pred_rows["class_id"].append(int(c))
            pred_rows["score"].append(float(part.pred.scores[i]))
            pred_rows["threshold"].append(threshold)
            pred_rows["status"].append(statuses[i])
            pred_rows["matched_gt_track_ids"].append([int(part.gt.track_ids[j]) for j in np.flatnonzero(owner == i)])
            near = float(part.nearest[i])
            pred_rows["nearest_gt_m"].append(None if filled or not np.isfinite(near) else near)
            pred_rows["best_iou"].append(1.0 - near if filled else None)
    gt_table = pa.table(gt_rows, schema=global_gt_spec.SCHEMA)
    pred_table = pa.table(pred_rows, schema=gmap_matches_spec.SCHEMA)
    order = pc.sort_indices(pred_table, sort_keys=[("instance_id", "ascending")])
    return (global_gt_spec.validate(gt_table, source=f"scene {scene_id} global_gt"),
            gmap_matches_spec.validate(pred_table.take(order), source=f"scene {scene_id} gmap_matches"))
