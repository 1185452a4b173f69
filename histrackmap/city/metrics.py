"""City-scale scores: G-mAP (Global_Instance_Match of docs/metrics.md over the whole city) and GAP
(GlobalMapNet's), per location and by how many scenes drove an area.

G-mAP at city scale: the GT instances are the city GT's elements (`gt`), drawn on G-mAP's
0.15 m grid by tiles (`tiles`: sparse masks, bounded memory); dividers and boundaries become
K = 200 points by farthest point sampling of their pixel centres; ped crossings keep the mask.
The predictions are the fused city map's elements with their fused scores. Matching is the
scene's (`histrackmap.metrics.gmap`: the directed cost and Alg. 1 with tau_valid for lines,
IoU >= t on the grid for crossings), over the city at once.

GAP at city scale: one map (the city map) against the city GT cut to the union of the scenes'
driven areas (`histrackmap.metrics.gap`).

Breakdown by drives (`region.DRIVE_BUCKETS`: 1, 2-3, 4+): each GT element and each prediction
gets the (upper) median, over its points (lines: the middles of 20 equal stretches; crossings:
its representative point), of how many scenes' driven areas contain them. G-mAP by bucket comes
from the one city-wide matching: a bucket's N_gt is its GT, a prediction's TPs there are the
bucket's GTs it covered, and it is an FP there when it is an FP and lies in the bucket. GAP (a
nearest-GT matching) is scored per bucket on its own: its GT against its predictions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.city.gmn_gt import GmnMap
from histrackmap.city.gt import CityGT, element_lines
from histrackmap.city.region import DRIVE_BUCKETS, bucket_of, drive_counts
from histrackmap.city.state import CityMap
from histrackmap.city.tiles import SparseMask, fps_points, geometry_mask, sparse_iou
from histrackmap.metrics.ap import mean_defined
from histrackmap.metrics.config import SHORT_CLASS, MetricsConfig
from histrackmap.metrics.gap import GapRecords, clip_gt, gap_records, gap_thresholds, summarise
from histrackmap.metrics.gmap import _instance_match, _polygon_match, directed_cost
from histrackmap.metrics.records import ClassRecords
from histrackmap.types import MapClass

FloatArray = NDArray[np.float64]
PED = int(MapClass.PED_CROSSING)
SAMPLES = 20


@dataclass(frozen=True, eq=False)
class ScoredGT:
    """One class of the city GT, ready to match: masks, FPS points, drive buckets."""

    gt_ids: NDArray[np.int64]
    masks: list[SparseMask]
    points: list[FloatArray]
    lines: list[list[FloatArray]]  # polylines per element (GAP)
    bucket: NDArray[np.object_]


@dataclass(frozen=True, eq=False)
class ScoredPredictions:
    element_ids: NDArray[np.int64]
    scores: FloatArray
    geometries: list[shapely.Geometry]
    bucket: NDArray[np.object_]


def _median_drives(areas: list[shapely.Geometry], samples: list[FloatArray]) -> NDArray[np.int64]:
    if not samples:
        return np.zeros(0, dtype=np.int64)
    counts = drive_counts(areas, np.concatenate(samples))
    owner = np.repeat(np.arange(len(samples)), [len(s) for s in samples])
    return np.array([int(np.sort(counts[owner == k])[len(samples[k]) // 2]) for k in range(len(samples))],
                    dtype=np.int64)


def _samples(geometries: list[shapely.Geometry], crossing: bool) -> list[FloatArray]:
    """Where an element is, for its drive count: a crossing's representative point; a line's 20
    points at the middles of 20 equal stretches of its length (GT and predictions alike)."""
    if crossing:
        return [shapely.get_coordinates(shapely.point_on_surface(g)) for g in geometries]
    fractions = (np.arange(SAMPLES) + 0.5) / SAMPLES
    return [shapely.get_coordinates(shapely.line_interpolate_point(g, fractions, normalized=True)) for g in geometries]


def scored_gt(gt: CityGT, areas: list[shapely.Geometry], config: MetricsConfig) -> list[ScoredGT]:
    out = []
    for c in MapClass:
        elements = [e for e in gt.elements if e.class_id == c]
        masks = [geometry_mask(e.geometry, config.gmap_cell_m, filled=c == MapClass.PED_CROSSING) for e in elements]
        points = [np.zeros((0, 2)) if c == MapClass.PED_CROSSING else fps_points(m, config.gmap_num_points)
                  for m in masks]
        samples = _samples([e.geometry for e in elements], c == MapClass.PED_CROSSING)
        out.append(ScoredGT(np.array([e.gt_id for e in elements], dtype=np.int64), masks, points,
                            [element_lines(e) for e in elements], bucket_of(_median_drives(areas, samples))))
    return out


def scored_predictions(city: CityMap, areas: list[shapely.Geometry]) -> list[ScoredPredictions]:
    out = []
    for c in MapClass:
        elements = [e for e in city.elements if e.class_id == c]
        geometries = [e.geometry() for e in elements]
        counts = _median_drives(areas, _samples(geometries, c == MapClass.PED_CROSSING))
        out.append(ScoredPredictions(np.array([e.element_id for e in elements], dtype=np.int64),
                                     np.array([e.score for e in elements], dtype=np.float64), geometries,
                                     bucket_of(counts)))
    return out


def _gmap_class(c: int, gt: ScoredGT, pred: ScoredPredictions, config: MetricsConfig,
                buckets: tuple[str | None, ...]) -> dict[str | None, ClassRecords]:
    """One matching over the whole city; per bucket (None: all) its records: a prediction counts
    the GTs of the bucket it covered as TPs, and is an FP there when it is an FP and lies in it."""
    gt_rows, pred_rows = np.arange(len(gt.gt_ids)), np.arange(len(pred.element_ids))
    scores = pred.scores[pred_rows]
    if c == PED:
        thresholds = config.gmap_iou_thresholds
        pred_masks = [geometry_mask(pred.geometries[i], config.gmap_cell_m, filled=True) for i in pred_rows]
        gt_boxes = np.array([shapely.bounds(shapely.MultiPoint(gt.masks[j].pixel_centres())) if gt.masks[j].area_px
                             else [np.inf] * 4 for j in gt_rows]).reshape(-1, 4)
        iou = np.zeros((len(pred_rows), len(gt_rows)))
        for a, i in enumerate(pred_rows):
            bx = shapely.bounds(pred.geometries[i])
            near = np.flatnonzero((gt_boxes[:, 0] <= bx[2] + 1) & (gt_boxes[:, 2] >= bx[0] - 1)
                                  & (gt_boxes[:, 1] <= bx[3] + 1) & (gt_boxes[:, 3] >= bx[1] - 1))
            for b in near:
                iou[a, b] = sparse_iou(pred_masks[a], gt.masks[gt_rows[b]])
        columns = [_polygon_match(iou, scores, t) for t in thresholds]
    else:
        thresholds = config.gmap_distance_thresholds_m
        lines = [shapely.get_coordinates(pred.geometries[i]) for i in pred_rows]
        cost = directed_cost([gt.points[j] for j in gt_rows], lines, max(thresholds) + config.gmap_tau_valid_m)
        columns = [_instance_match(cost, scores, t, config.gmap_tau_valid_m) for t in thresholds]
    width = len(thresholds)
    fp = np.stack([col[1] for col in columns], axis=1).reshape(len(pred_rows), width)
    owner = np.stack([col[2] for col in columns]).reshape(width, len(gt_rows))  # (T, G) covering prediction
    out = {}
    for bucket in buckets:
        in_gt = np.ones(len(gt_rows), dtype=bool) if bucket is None else gt.bucket == bucket
        in_pred = np.ones(len(pred_rows), dtype=bool) if bucket is None else pred.bucket == bucket
        tp_b = np.zeros((len(pred_rows), width))
        for t in range(width):
            covered = owner[t][in_gt & (owner[t] >= 0)]
            np.add.at(tp_b[:, t], covered, 1.0)
        fp_b = fp * in_pred[:, None]
        keep = (tp_b + fp_b).sum(axis=1) > 0
        out[bucket] = ClassRecords.build(thresholds, int(in_gt.sum()), scores[keep], tp_b[keep], fp_b[keep],
                                         np.full(int(keep.sum()), -1), pred.element_ids[keep])
    return out


def _gap_class(gt: ScoredGT, pred: ScoredPredictions, gt_rows, pred_rows, area: shapely.Geometry,  # noqa: ANN001
               thresholds: tuple[float, ...]) -> GapRecords:
    lines = clip_gt([line for j in gt_rows for line in gt.lines[j]], area)
    preds = [shapely.get_coordinates(g.exterior if g.geom_type == "Polygon" else g)
             for g in (pred.geometries[i] for i in pred_rows)]
    return gap_records(preds, pred.scores[pred_rows], lines, thresholds)


def _gap_by_bucket(gt: ScoredGT, pred: ScoredPredictions, area: shapely.Geometry, thresholds: tuple[float, ...],
                   buckets: tuple[str | None, ...]) -> dict[str | None, GapRecords]:
    """GAP per bucket: its GT (cut to the driven area) against its predictions."""
    out = {}
    for bucket in buckets:
        gt_rows = np.flatnonzero(gt.bucket == bucket) if bucket is not None else np.arange(len(gt.gt_ids))
        pred_rows = np.flatnonzero(pred.bucket == bucket) if bucket is not None else np.arange(len(pred.element_ids))
        out[bucket] = _gap_class(gt, pred, gt_rows, pred_rows, area, thresholds)
    return out


def _gmn_by_bucket(gt_lines: list[FloatArray], pred: ScoredPredictions, area: shapely.Geometry,
                   areas: list[shapely.Geometry], thresholds: tuple[float, ...], buckets: tuple[str | None, ...]
                   ) -> dict[str | None, GapRecords]:
    """GAP on GlobalMapNet's GT: its lines cut to the driven area; per bucket the pieces whose
    (upper) median drive count falls in it, against the bucket's predictions."""
    pieces = clip_gt(gt_lines, area)
    piece_bucket = bucket_of(_median_drives(areas, _samples([shapely.LineString(p) for p in pieces], False)))
    preds = [shapely.get_coordinates(g.exterior if g.geom_type == "Polygon" else g) for g in pred.geometries]
    out = {}
    for bucket in buckets:
        gt_rows = np.arange(len(pieces)) if bucket is None else np.flatnonzero(piece_bucket == bucket)
        pred_rows = np.arange(len(preds)) if bucket is None else np.flatnonzero(pred.bucket == bucket)
        out[bucket] = gap_records([preds[i] for i in pred_rows], pred.scores[pred_rows], [pieces[j] for j in gt_rows],
                                  thresholds)
    return out


def _metrics(gts: list[ScoredGT], preds: list[ScoredPredictions], area: shapely.Geometry,
             config: MetricsConfig, gmn_gt: GmnMap | None = None, areas: list[shapely.Geometry] | None = None,
             ) -> dict[str | None, dict]:
    buckets = (None,) + tuple(name for name, _, _ in DRIVE_BUCKETS)
    thresholds = gap_thresholds(config.roi)
    per_class = [(_gmap_class(int(c), gts[int(c)], preds[int(c)], config, buckets),
                  _gap_by_bucket(gts[int(c)], preds[int(c)], area, thresholds, buckets) if gmn_gt is None else
                  _gmn_by_bucket(gmn_gt.of_class(int(c)), preds[int(c)], area, areas or [], thresholds, buckets))
                 for c in MapClass]
    out: dict[str | None, dict] = {}
    for bucket in buckets:
        gap = summarise([gap_parts[bucket] for _, gap_parts in per_class])
        row: dict = {}
        for c, (records, _) in zip(MapClass, per_class):
            short = SHORT_CLASS[int(c)]
            row[f"GmAP_{short}"] = records[bucket].ap()  # G-mAP's class AP, named as in scene_report
            row[f"GMN_GAP_{short}"] = gap[f"GAP_{c.label}"]  # GlobalMapNet's GAP
            row[f"n_gt_{short}"] = records[bucket].n_gt
            row[f"n_pred_{short}"] = int(np.count_nonzero(preds[int(c)].bucket == bucket)) if bucket is not None \
                else len(preds[int(c)].element_ids)
        row["GmAP"] = mean_defined([row[f"GmAP_{SHORT_CLASS[int(c)]}"] for c in MapClass])
        row["GMN_mGAP"] = gap["mGAP"]
        out[bucket] = row
    return out


def city_metrics(city: CityMap, gt: CityGT, config: MetricsConfig, gmn_gt: GmnMap | None = None) -> dict:
    """{"all": metrics, "by_drives": {"1": ..., "2-3": ..., "4+": ...}} for one location. Keys as in
    scene_report: G-mAP `GmAP`, `GmAP_<class>`; GlobalMapNet's GAP `GMN_mGAP`, `GMN_GAP_<class>`;
    `n_gt_<class>`, `n_pred_<class>`. G-mAP is scored on `gt` (the paper protocol's city GT);
    GlobalMapNet's GAP on `gmn_gt` (its own GT map, `histrackmap.city.scene_gt`) where given, else
    on `gt` too."""
    areas = [s.area for s in city.scenes]
    area = shapely.union_all(np.array(areas, dtype=object)) if areas else shapely.Polygon()
    gts = scored_gt(gt, areas, config)
    preds = scored_predictions(city, areas)
    scores = _metrics(gts, preds, area, config, gmn_gt, areas)
    return {"all": scores[None], "by_drives": {name: scores[name] for name, _, _ in DRIVE_BUCKETS}}
