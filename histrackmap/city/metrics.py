"""City-scale scores: G-mAP (Global_Instance_Match of docs/metrics.md over the whole city) and GAP
(GlobalMapNet's), per location and by how many scenes drove an area.

G-mAP at city scale: the GT instances are the city GT's elements (`gt`), drawn on G-mAP's
0.15 m grid by tiles (`tiles`: sparse masks, bounded memory); dividers and boundaries become
K = 200 points by farthest point sampling of their pixel centres; ped crossings keep the mask.
The predictions are the fused city map's elements with their fused scores. Matching is the
scene's (`histrackmap.metrics.gmap`: the directed cost and Alg. 1 with tau_valid for lines,
IoU >= t on the grid for crossings), over the city at once.

GAP at city scale: one map (the city map) against the city GT cut to the union of the scenes'
driven areas (`histrackmap.metrics.gap`); given GlobalMapNet's own GT map (`gmn_gt`,
`histrackmap.city.scene_gt`), against its lines cut so, each piece bucketed by its own median drive
count. Every per-element input (masks, FPS points, drive counts, the cuts) comes from
`score_inputs.ScoreInputs`, kept between scores of one city.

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
from histrackmap.city.gt import CityGT
from histrackmap.city.region import DRIVE_BUCKETS, bucket_of
from histrackmap.city.score_inputs import GmnEntry, ScoreInputs, samples_of
from histrackmap.city.state import CityMap
from histrackmap.city.tiles import SparseMask, sparse_iou
from histrackmap.metrics.ap import mean_defined
from histrackmap.metrics.config import SHORT_CLASS, MetricsConfig
from histrackmap.metrics.gap import GapRecords, gap_records, gap_thresholds, summarise
from histrackmap.metrics.gmap import _instance_match, _polygon_match, directed_cost
from histrackmap.metrics.records import ClassRecords
from histrackmap.types import MapClass

FloatArray = NDArray[np.float64]
PED = int(MapClass.PED_CROSSING)


@dataclass(frozen=True, eq=False)
class ScoredGT:
    """One class of the city GT, ready to match: masks, FPS points, drive buckets, GAP's cut polylines."""

    gt_ids: NDArray[np.int64]
    masks: list[SparseMask | None]  # crossings: their masks (lines: None)
    boxes: FloatArray  # (G, 4) boxes of the masks' pixel centres
    points: list[FloatArray]
    cut: list[list[FloatArray]]  # per element, its polylines cut to the driven area (GAP)
    bucket: NDArray[np.object_]


@dataclass(frozen=True, eq=False)
class ScoredPredictions:
    element_ids: NDArray[np.int64]
    scores: FloatArray
    geometries: list[shapely.Geometry]
    coords: list[FloatArray]
    masks: list[SparseMask | None]
    bucket: NDArray[np.object_]


def _median(counts: NDArray[np.int64]) -> int:
    return int(np.sort(counts)[len(counts) // 2])


def _samples(geometries: list[shapely.Geometry], crossing: bool) -> list[FloatArray]:
    return samples_of(geometries, crossing)


def scored_classes(inputs: ScoreInputs, city: CityMap, gt: CityGT) -> tuple[list[ScoredGT], list[ScoredPredictions]]:
    """The city's GT and predictions per class from the per-element inputs (brought up to date)."""
    gt_entries, pred_entries = inputs.entries(gt.elements, city.elements)
    gts, preds = [], []
    for c in MapClass:
        rows = [k for k, e in enumerate(gt.elements) if e.class_id == c]
        gt_of_class = [gt_entries[k] for k in rows]
        gts.append(ScoredGT(np.array([gt.elements[k].gt_id for k in rows], dtype=np.int64), [e.mask for e in gt_of_class],
                            np.array([e.box for e in gt_of_class]).reshape(-1, 4), [e.points for e in gt_of_class],
                            [e.cut for e in gt_of_class], bucket_of(np.array([_median(e.counts) for e in gt_of_class],
                                                                              dtype=np.int64))))
        rows = [k for k, e in enumerate(city.elements) if e.class_id == c]
        entries = [pred_entries[k] for k in rows]
        preds.append(ScoredPredictions(np.array([city.elements[k].element_id for k in rows], dtype=np.int64),
                                       np.array([city.elements[k].score for k in rows], dtype=np.float64),
                                       [e.geometry for e in entries], [e.coords for e in entries],
                                       [e.mask for e in entries],
                                       bucket_of(np.array([_median(e.counts) for e in entries], dtype=np.int64))))
    return gts, preds


def _gmap_class(c: int, gt: ScoredGT, pred: ScoredPredictions, config: MetricsConfig,
                buckets: tuple[str | None, ...]) -> dict[str | None, ClassRecords]:
    """One matching over the whole city; per bucket (None: all) its records: a prediction counts
    the GTs of the bucket it covered as TPs, and is an FP there when it is an FP and lies in it."""
    gt_rows, pred_rows = np.arange(len(gt.gt_ids)), np.arange(len(pred.element_ids))
    scores = pred.scores[pred_rows]
    if c == PED:
        thresholds = config.gmap_iou_thresholds
        pred_masks = [pred.masks[i] for i in pred_rows]
        gt_boxes = gt.boxes[gt_rows]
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
        lines = [pred.coords[i] for i in pred_rows]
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


def _gap_class(gt: ScoredGT, pred: ScoredPredictions, gt_rows, pred_rows,  # noqa: ANN001
               thresholds: tuple[float, ...]) -> GapRecords:
    lines = [line for j in gt_rows for line in gt.cut[j]]
    return gap_records([pred.coords[i] for i in pred_rows], pred.scores[pred_rows], lines, thresholds)


def _gap_by_bucket(gt: ScoredGT, pred: ScoredPredictions, thresholds: tuple[float, ...],
                   buckets: tuple[str | None, ...]) -> dict[str | None, GapRecords]:
    """GAP per bucket: its GT (cut to the driven area) against its predictions."""
    out = {}
    for bucket in buckets:
        gt_rows = np.flatnonzero(gt.bucket == bucket) if bucket is not None else np.arange(len(gt.gt_ids))
        pred_rows = np.flatnonzero(pred.bucket == bucket) if bucket is not None else np.arange(len(pred.element_ids))
        out[bucket] = _gap_class(gt, pred, gt_rows, pred_rows, thresholds)
    return out


def _gmn_by_bucket(entries: list[GmnEntry], pred: ScoredPredictions, thresholds: tuple[float, ...],
                   buckets: tuple[str | None, ...]) -> dict[str | None, GapRecords]:
    """GAP on GlobalMapNet's GT: its lines cut to the driven area; per bucket the pieces whose
    (upper) median drive count falls in it, against the bucket's predictions."""
    pieces = [piece for e in entries for piece in e.cut]
    piece_bucket = bucket_of(np.array([m for e in entries for m in e.medians], dtype=np.int64))
    out = {}
    for bucket in buckets:
        gt_rows = np.arange(len(pieces)) if bucket is None else np.flatnonzero(piece_bucket == bucket)
        pred_rows = np.arange(len(pred.coords)) if bucket is None else np.flatnonzero(pred.bucket == bucket)
        out[bucket] = gap_records([pred.coords[i] for i in pred_rows], pred.scores[pred_rows],
                                  [pieces[j] for j in gt_rows], thresholds)
    return out


def _metrics(gts: list[ScoredGT], preds: list[ScoredPredictions], config: MetricsConfig,
             gmn: list[list[GmnEntry]] | None = None) -> dict[str | None, dict]:
    buckets = (None,) + tuple(name for name, _, _ in DRIVE_BUCKETS)
    thresholds = gap_thresholds(config.roi)
    per_class = [(_gmap_class(int(c), gts[int(c)], preds[int(c)], config, buckets),
                  _gap_by_bucket(gts[int(c)], preds[int(c)], thresholds, buckets) if gmn is None else
                  _gmn_by_bucket(gmn[int(c)], preds[int(c)], thresholds, buckets)) for c in MapClass]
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


def city_metrics(city: CityMap, gt: CityGT, config: MetricsConfig, gmn_gt: GmnMap | None = None, *,
                 inputs: ScoreInputs | None = None) -> dict:
    """{"all": metrics, "by_drives": {"1": ..., "2-3": ..., "4+": ...}} for one location. Keys as in
    scene_report: G-mAP `GmAP`, `GmAP_<class>`; GlobalMapNet's GAP `GMN_mGAP`, `GMN_GAP_<class>`;
    `n_gt_<class>`, `n_pred_<class>`. G-mAP is scored on `gt` (the paper protocol's city GT);
    GlobalMapNet's GAP on `gmn_gt` (its own GT map, `histrackmap.city.scene_gt`) where given, else
    on `gt` too. `inputs`: the per-element inputs kept from scoring this city before (updated in
    place; None: computed afresh). The result is the same either way."""
    if inputs is None:
        inputs = ScoreInputs(config)
    elif inputs.config != config:
        raise ValueError("city_metrics: the kept score inputs were made with another MetricsConfig")
    gmn_lines = None if gmn_gt is None else list(zip(gmn_gt.class_ids.tolist(), gmn_gt.lines))
    inputs.update(city.scenes, gt.elements, city.elements, gmn_lines)
    gts, preds = scored_classes(inputs, city, gt)
    gmn = None
    if gmn_lines is not None:
        entries = inputs.gmn_entries(gmn_lines)
        gmn = [[e for (c, _), e in zip(gmn_lines, entries) if c == int(k)] for k in MapClass]
    scores = _metrics(gts, preds, config, gmn)
    return {"all": scores[None], "by_drives": {name: scores[name] for name, _, _ in DRIVE_BUCKETS}}
