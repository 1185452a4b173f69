"""GAP: GlobalMapNet's global-map AP (its `plugin/datasets/evaluation/scene_eval.py`), reproduced.

Per global map (a scene's, or a city's) and class:
- GT: each GT polyline intersected with the map's driven area (the union of its frames' ROI
  boxes, `histrackmap.city.region`); a cut that falls apart gives one GT per piece.
- Predictions: every element of the map (crossings as their closed exterior ring), all scores.
- Both resampled to 200 points evenly by arc length; chamfer distance of the point sets (mean of
  the two directed mean nearest-point distances); each prediction, by descending score, is
  compared with its nearest GT only: TP if within the threshold and that GT is still free, else FP.
Records of all maps pool per class (sorted again by score); recall = cumTP / max(N_gt, eps),
precision = cumTP / max(cumTP + cumFP, eps); AP "area"; thresholds 0.5 / 1.0 / 1.5 m (60 x 30)
or 1.0 / 1.5 / 2.0 m (100 x 50); GAP_class = mean over thresholds, mGAP = mean over classes.
Sorting is numpy's default `argsort(-score)` as in that code, so ties break as it breaks them.

One difference, by choice: a class with no GT has AP null here (skipped in means, as every metric
of this project); GlobalMapNet's code gives it 0 and averages it in.
The nearest GT is found by `histrackmap.metrics.chamfer.nearest_gt` (exact where the distance is
within the largest threshold, which is all the matching looks at; ties to the lower GT index, as
numpy's argmin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.geometry.polyline import resample_polylines
from histrackmap.metrics.ap import average_precision
from histrackmap.metrics.chamfer import nearest_gt as nearest_gt_within
from histrackmap.types import MapClass, Roi

FloatArray = NDArray[np.float64]
INTERP_NUM = 200
_EPS = float(np.finfo(np.float32).eps)


def gap_thresholds(roi: Roi) -> tuple[float, ...]:
    return (1.0, 1.5, 2.0) if (roi.x_extent_m, roi.y_extent_m) == (100.0, 50.0) else (0.5, 1.0, 1.5)


def clip_gt(lines: list[FloatArray], area: shapely.Geometry | None) -> list[FloatArray]:
    """GlobalMapNet's cut of GT polylines to the driven area: one polyline per piece inside."""
    if area is None:
        return [np.asarray(line, dtype=np.float64) for line in lines]
    shapely.prepare(area)
    out = []
    for line in lines:
        geometry = shapely.LineString(line)
        # wholly inside, simple and open: the cut is the line itself (a self-crossing line falls apart at
        # its crossings, a ring may start elsewhere: those go through the intersection, as GlobalMapNet's)
        if shapely.is_simple(geometry) and not shapely.is_closed(geometry) and shapely.contains_properly(area, geometry):
            out.append(np.asarray(line, dtype=np.float64))
            continue
        cut = shapely.intersection(area, geometry)
        for piece in shapely.get_parts(cut):
            if piece.geom_type == "LineString" and not piece.is_empty:
                out.append(shapely.get_coordinates(piece))
    return out


def match_map(pred_lines: list[FloatArray], scores: FloatArray, gt_lines: list[FloatArray],
              thresholds: tuple[float, ...]) -> tuple[FloatArray, FloatArray]:
    """One map and class: (P, T) TP and FP of each prediction (GlobalMapNet's `instance_match`)."""
    n_pred, width = len(pred_lines), len(thresholds)
    tp = np.zeros((n_pred, width))
    fp = np.zeros((n_pred, width))
    if n_pred == 0:
        return tp, fp
    if not gt_lines:
        fp[:] = 1.0
        return tp, fp
    pred = resample_polylines(pred_lines, INTERP_NUM)
    gt = resample_polylines(gt_lines, INTERP_NUM)
    nearest, nearest_gt = nearest_gt_within(pred, np.zeros(len(pred), dtype=np.int64), gt,
                                            np.zeros(len(gt), dtype=np.int64), max(thresholds))
    order = np.argsort(-np.asarray(scores, dtype=np.float64))
    for t, threshold in enumerate(thresholds):
        covered = np.zeros(len(gt_lines), dtype=bool)
        for i in order:
            if nearest[i] <= threshold and not covered[nearest_gt[i]]:
                covered[nearest_gt[i]] = True
                tp[i, t] = 1.0
            else:
                fp[i, t] = 1.0
    return tp, fp


@dataclass(frozen=True, eq=False)
class GapRecords:
    """One class's pooled records: score, tp and fp (P, T), and the GT count."""

    thresholds: tuple[float, ...]
    score: FloatArray
    tp: FloatArray
    fp: FloatArray
    n_gt: int

    @staticmethod
    def pool(parts: list["GapRecords"]) -> "GapRecords":
        return GapRecords(parts[0].thresholds, np.concatenate([p.score for p in parts]),
                          np.concatenate([p.tp for p in parts]), np.concatenate([p.fp for p in parts]),
                          sum(p.n_gt for p in parts))

    def ap_per_threshold(self) -> list[float | None]:
        if self.n_gt <= 0:
            return [None] * len(self.thresholds)
        order = np.argsort(-self.score)
        out = []
        for t in range(len(self.thresholds)):
            cum_tp = np.cumsum(self.tp[order, t])
            cum_fp = np.cumsum(self.fp[order, t])
            out.append(average_precision(cum_tp / max(self.n_gt, _EPS), cum_tp / np.maximum(cum_tp + cum_fp, _EPS)))
        return out

    def ap(self) -> float | None:
        values = self.ap_per_threshold()
        return None if values[0] is None else float(np.mean(values))


def gap_records(pred_lines: list[FloatArray], scores: FloatArray, gt_lines: list[FloatArray],
                thresholds: tuple[float, ...]) -> GapRecords:
    tp, fp = match_map(pred_lines, scores, gt_lines, thresholds)
    return GapRecords(tuple(thresholds), np.asarray(scores, dtype=np.float64).reshape(-1), tp, fp, len(gt_lines))


def summarise(per_class: list[GapRecords]) -> dict:
    """{"GAP_<class>": AP, ..., "mGAP": mean over classes with GT, "AP_at": per class per threshold}."""
    out: dict = {}
    aps = []
    for c, records in zip(MapClass, per_class):
        ap = records.ap()
        out[f"GAP_{c.label}"] = ap
        out[f"n_gt_{c.label}"] = records.n_gt
        out[f"n_pred_{c.label}"] = len(records.score)
        out[f"AP_at_{c.label}"] = {f"{t:g}": v for t, v in zip(records.thresholds, records.ap_per_threshold())}
        if ap is not None:
            aps.append(ap)
    out["mGAP"] = float(np.mean(aps)) if aps else None
    return out
