"""mAP and C-mAP: per-frame chamfer matching of predictions to ground truth (docs/metrics.md).

Both follow MapTracker's evaluation code: per frame and class, predictions in descending score
(stable) are each compared with their nearest GT only; a TP needs that chamfer <= tau and that GT
still free. mAP counts every prediction (a frame without GT of the class: all FP); C-mAP skips
frames without GT or without predictions of the class and then applies the consistency rule.
The matching is vectorised over the whole scene: with a global stable ranking, a prediction is a
TP at tau iff it is within tau of its nearest GT and ranks first among those that are.
"""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.geometry.polyline import resample_polylines
from histrackmap.metrics.ap import ranking
from histrackmap.metrics.chamfer import nearest_gt
from histrackmap.metrics.config import MetricsConfig
from histrackmap.metrics.inputs import Elements
from histrackmap.metrics.records import ClassRecords, MetricRecords
from histrackmap.types import NUM_CLASSES

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SIMPLIFY_TOLERANCE_M = 0.2
MAPTR_BUFFER_M = 2.0
CMAP_MATCHING_POINTS = 20


def simplify_polylines(polylines: list[FloatArray], tolerance_m: float = SIMPLIFY_TOLERANCE_M) -> list[FloatArray]:
    """`simplify(tolerance, preserve_topology=True)` of each polyline (the eval GT of docs/data.md).

    A polyline that would simplify to fewer than 2 points (zero length) is kept as it is.
    """
    if not polylines:
        return []
    counts = np.fromiter((len(p) for p in polylines), dtype=np.int64, count=len(polylines))
    flat = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines])
    lines = shapely.linestrings(flat, indices=np.repeat(np.arange(len(polylines)), counts))
    simple = shapely.simplify(lines, tolerance_m, preserve_topology=True)
    coords, owner = shapely.get_coordinates(simple, return_index=True)
    out_counts = np.bincount(owner, minlength=len(polylines))
    pieces = np.split(coords, np.cumsum(out_counts)[:-1])
    return [piece if len(piece) >= 2 else np.asarray(original, dtype=np.float64)
            for piece, original in zip(pieces, polylines)]


def resample_maptr(polylines: list[FloatArray], num_points: int) -> FloatArray:
    """MapTR's prediction sampling: a polyline that already has `num_points` points is kept."""
    out = resample_polylines(polylines, num_points)
    for i, line in enumerate(polylines):
        if len(line) == num_points:
            out[i] = line
    return out


def _buffer_filter(pred_points: FloatArray, gt_points: FloatArray):  # noqa: ANN202
    """MapTR's pre-filter: a pair is compared only where the 2 m flat-cap, mitre-joined buffers of
    the two polylines intersect."""
    pred_buffers = shapely.buffer(shapely.linestrings(pred_points), MAPTR_BUFFER_M, cap_style="flat",
                                  join_style="mitre")
    gt_buffers = shapely.buffer(shapely.linestrings(gt_points), MAPTR_BUFFER_M, cap_style="flat",
                                join_style="mitre")

    def allowed(pair_pred: IntArray, pair_gt: IntArray) -> NDArray[np.bool_]:
        return shapely.intersects(pred_buffers[pair_pred], gt_buffers[pair_gt])

    return allowed


def match_frames(pred_points: FloatArray, pred: Elements, gt_points: FloatArray, gt: Elements,
                 thresholds: tuple[float, ...], pair_filter=None) -> tuple[NDArray[np.bool_], IntArray]:  # noqa: ANN001
    """TP flags (P, T) of the per-frame nearest-GT matching, and each prediction's nearest GT
    (-1 where none is within the largest threshold)."""
    pred_group = pred.frame_index * NUM_CLASSES + pred.class_id
    gt_group = gt.frame_index * NUM_CLASSES + gt.class_id
    dist, nearest = nearest_gt(pred_points, pred_group, gt_points, gt_group, max(thresholds), pair_filter)
    tp = np.zeros((len(pred), len(thresholds)), dtype=bool)
    order = ranking(pred.score)
    for t, tau in enumerate(thresholds):
        ranked = order[dist[order] <= tau]
        _, first = np.unique(nearest[ranked], return_index=True)
        tp[ranked[first], t] = True
    return tp, nearest


def _class_records(tp: NDArray[np.bool_], pred: Elements, rows: IntArray, gt: Elements,
                   thresholds: tuple[float, ...], keep: NDArray[np.bool_]
                   ) -> tuple[ClassRecords, ClassRecords, ClassRecords]:
    parts = []
    for c in range(NUM_CLASSES):
        sel = np.flatnonzero(keep & (pred.class_id == c))
        tp_c = tp[sel].astype(np.float64)
        parts.append(ClassRecords.build(
            thresholds, int(np.sum(gt.class_id == c)), pred.score[sel], tp_c, 1.0 - tp_c,
            pred.frame_index[sel], rows[sel]))
    return parts[0], parts[1], parts[2]  # NUM_CLASSES == 3


def map_records(gt: Elements, pred: Elements, config: MetricsConfig) -> MetricRecords:
    """mAP records: eval GT (simplified) and predictions at 200 points (MapTR: 100, buffer filter)."""
    n = config.num_points
    gt_points = resample_polylines(simplify_polylines(gt.points), n)
    if config.protocol == "maptr":
        pred_points = resample_maptr(pred.points, n)
        pair_filter = _buffer_filter(pred_points, gt_points)
    else:
        pred_points = resample_polylines(pred.points, n)
        pair_filter = None
    thresholds = config.chamfer_thresholds_m
    tp, _ = match_frames(pred_points, pred, gt_points, gt, thresholds, pair_filter)
    keep = np.ones(len(pred), dtype=bool)
    return MetricRecords("map", _class_records(tp, pred, np.arange(len(pred)), gt, thresholds, keep))


def cmap_gt_points(gt: Elements, num_points: int = 200) -> FloatArray:
    """C-mAP's scoring GT: eval GT -> 20-point matching vectors -> `num_points` points."""
    matching = resample_polylines(simplify_polylines(gt.points), CMAP_MATCHING_POINTS)
    return resample_polylines(list(matching), num_points)


def consistent_tp(tp: NDArray[np.bool_], nearest: IntArray, pred: Elements, gt: Elements) -> NDArray[np.bool_]:
    """MapTracker's consistency rule, per scene and class: a record's GT track is that of its
    matched GT (-1 if unmatched); the first prediction track seen on a GT track owns it; a later
    record on that GT track from another prediction track becomes FP.

    As in MapTracker's tool, a record looks its match up through its prediction track id: with
    two predictions of one track in one frame and class, both take the match of the last one.
    """
    out = tp.copy()
    n = len(pred)
    if n == 0:
        return out
    frame_class_track = np.stack([pred.frame_index, pred.class_id, pred.track_id], axis=1)
    _, group, = np.unique(frame_class_track, axis=0, return_inverse=True)
    group = group.reshape(-1)
    last_of_group = np.zeros(group.max() + 1, dtype=np.int64)
    last_of_group[group] = np.arange(n)  # later rows overwrite: the last row of each group wins
    lookup = last_of_group[group]
    gt_track = np.where(nearest >= 0, gt.track_id[np.maximum(nearest, 0)], -1)
    for t in range(tp.shape[1]):
        key = np.where(tp[lookup, t], gt_track[lookup], -1)
        class_key = np.stack([pred.class_id, key], axis=1)
        _, first, inverse = np.unique(class_key, axis=0, return_index=True, return_inverse=True)
        owner = pred.track_id[first][inverse.reshape(-1)]
        out[:, t] = tp[:, t] & (pred.track_id == owner)
    return out


def cmap_records(gt: Elements, pred: Elements, pred_rows: IntArray, config: MetricsConfig) -> MetricRecords:
    """C-mAP records. `pred` carries track ids (given or derived); `pred_rows` are their rows in
    the scene's predictions table. `gt` carries gt_track_id."""
    thresholds = config.chamfer_thresholds_m
    gt_points = cmap_gt_points(gt)
    pred_points = resample_polylines(pred.points, 200)
    tp, nearest = match_frames(pred_points, pred, gt_points, gt, thresholds)
    # Only frames with both GT and predictions of the class contribute.
    gt_groups = np.unique(gt.frame_index * NUM_CLASSES + gt.class_id)
    keep = np.isin(pred.frame_index * NUM_CLASSES + pred.class_id, gt_groups)
    kept = np.flatnonzero(keep)
    tp_kept = consistent_tp(tp[kept], nearest[kept], pred.take(kept), gt)
    tp_full = np.zeros_like(tp)
    tp_full[kept] = tp_kept
    return MetricRecords("cmap", _class_records(tp_full, pred, np.asarray(pred_rows), gt, thresholds, keep))
