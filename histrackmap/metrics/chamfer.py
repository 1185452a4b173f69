"""Chamfer distance between resampled polylines, and each prediction's nearest ground truth.

Chamfer(A, B) = 1/2 (mean_a min_b |a - b| + mean_b min_a |a - b|) over the points (docs/metrics.md).

`nearest_gt` is the hot path of mAP and C-mAP: for every prediction of a scene it finds the GT of
the same group (frame x class) with the smallest chamfer distance, and that distance, but only
where it is <= `cutoff` (the largest threshold): beyond it a prediction is a false positive at
every threshold, so which GT is nearest does not matter. That allows exact pruning:
- pairs whose bounding boxes are farther apart than `cutoff` are skipped (chamfer >= box gap);
- each point's distance to the other set's box bounds its nearest-point distance from below, so
  a pair is evaluated only while that bound is below the cutoff and the best distance found so
  far for the prediction (candidates visited by increasing bound; ties go to the lower GT index,
  as numpy's argmin does);
- the surviving pairs are evaluated exactly (all n x n point distances) in a compiled kernel whose
  inner loop vectorises.
`chamfer_matrix` is the plain vectorised numpy form (all pairs at once), the independent
reference the tests compare with.
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def chamfer_matrix(pred_points: FloatArray, gt_points: FloatArray) -> FloatArray:
    """(P, G) chamfer distances between (P, n, 2) and (G, m, 2) point sets (all predictions against
    one GT at a time, so memory stays at P x n x m)."""
    pred_points = np.asarray(pred_points, dtype=np.float64)
    gt_points = np.asarray(gt_points, dtype=np.float64)
    out = np.zeros((len(pred_points), len(gt_points)))
    for j, gt in enumerate(gt_points):
        diff = pred_points[:, :, None, :] - gt[None, None, :, :]  # (P, n, m, 2)
        dist = np.sqrt(np.einsum("...k,...k->...", diff, diff))
        out[:, j] = 0.5 * (dist.min(axis=2).mean(axis=1) + dist.min(axis=1).mean(axis=1))
    return out


_SLACK = 1e-9  # relative margin on the lower bounds, so that rounding can never prune a tie
# Reassociation lets the min / sum loops vectorise; no approximate functions (sqrt stays exact).
_FAST = {"nnan", "ninf", "nsz", "reassoc", "contract"}


@numba.njit(cache=True, fastmath=_FAST)
def _directed_sum(ax, ay, bx, by, mins):  # noqa: ANN001, ANN202
    """Sum over the points a of min_b |a - b| (outer loop over b so the inner one vectorises)."""
    for i in range(ax.shape[0]):
        mins[i] = np.inf
    for j in range(bx.shape[0]):
        qx = bx[j]
        qy = by[j]
        for i in range(ax.shape[0]):
            dx = ax[i] - qx
            dy = ay[i] - qy
            mins[i] = min(mins[i], dx * dx + dy * dy)
    total = 0.0
    for i in range(ax.shape[0]):
        total += np.sqrt(mins[i])
    return total


@numba.njit(cache=True, fastmath=_FAST)
def _box_lower_sum(ax, ay, box):  # noqa: ANN001, ANN202
    """Sum over the points a of their distance to a box: a lower bound of `_directed_sum`."""
    total = 0.0
    for i in range(ax.shape[0]):
        gx = max(0.0, max(box[0] - ax[i], ax[i] - box[2]))
        gy = max(0.0, max(box[1] - ay[i], ay[i] - box[3]))
        total += np.sqrt(gx * gx + gy * gy)
    return total


@numba.njit(cache=True)
def _nearest_kernel(pred_x, pred_y, pred_box, gt_x, gt_y, gt_box, pair_offsets, pair_gt, cutoff,  # noqa: ANN001
                    out_dist, out_gt):
    """Per prediction: the exact nearest GT among its candidate pairs, where its chamfer <= cutoff.

    Candidates are visited by increasing lower bound (distance of each point set to the other's
    box); visiting stops once the bound exceeds the best distance found or the cutoff. Ties go to
    the lower GT index.
    """
    denom = float(pred_x.shape[1] + gt_x.shape[1])
    mins = np.empty(max(pred_x.shape[1], gt_x.shape[1]))
    for p in range(pair_offsets.shape[0] - 1):
        start = pair_offsets[p]
        count = pair_offsets[p + 1] - start
        best = np.inf
        best_gt = -1
        if count == 0:
            out_dist[p] = best
            out_gt[p] = best_gt
            continue
        lower_ab = np.empty(count)
        lower_ba = np.empty(count)
        for k in range(count):
            g = pair_gt[start + k]
            lower_ab[k] = _box_lower_sum(pred_x[p], pred_y[p], gt_box[g])
            lower_ba[k] = _box_lower_sum(gt_x[g], gt_y[g], pred_box[p])
        lower = (lower_ab + lower_ba) / denom * (1.0 - _SLACK)
        for k in np.argsort(lower, kind="mergesort"):
            g = pair_gt[start + k]
            if lower[k] > cutoff or lower[k] > best:
                break
            if lower[k] == best and g > best_gt:
                continue
            s_ab = _directed_sum(pred_x[p], pred_y[p], gt_x[g], gt_y[g], mins)
            bound = (s_ab + lower_ba[k]) / denom * (1.0 - _SLACK)
            if bound > cutoff or bound > best or (bound == best and g > best_gt):
                continue
            value = (s_ab + _directed_sum(gt_x[g], gt_y[g], pred_x[p], pred_y[p], mins)) / denom
            if value <= cutoff and (value < best or (value == best and g < best_gt)):
                best = value
                best_gt = g
        out_dist[p] = best
        out_gt[p] = best_gt


def candidate_pairs(pred_group: IntArray, gt_group: IntArray) -> tuple[IntArray, IntArray]:
    """All (prediction, GT) index pairs of equal group, prediction-major, GT ascending."""
    pred_group = np.asarray(pred_group, dtype=np.int64)
    gt_group = np.asarray(gt_group, dtype=np.int64)
    gt_order = np.argsort(gt_group, kind="stable")
    sorted_groups = gt_group[gt_order]
    start = np.searchsorted(sorted_groups, pred_group, side="left")
    stop = np.searchsorted(sorted_groups, pred_group, side="right")
    count = stop - start
    pair_pred = np.repeat(np.arange(len(pred_group)), count)
    first = np.repeat(start - np.concatenate([[0], np.cumsum(count)[:-1]]), count)
    pair_gt = gt_order[np.arange(len(pair_pred)) + first] if len(pair_pred) else np.zeros(0, dtype=np.int64)
    # GT ascending within each prediction: stable sort kept equal groups in GT order.
    return pair_pred.astype(np.int64), pair_gt.astype(np.int64)


def bbox_gap(boxes_a: FloatArray, boxes_b: FloatArray) -> FloatArray:
    """Euclidean gap between axis-aligned boxes (min_x, min_y, max_x, max_y), row by row."""
    gap_x = np.maximum(0.0, np.maximum(boxes_a[:, 0] - boxes_b[:, 2], boxes_b[:, 0] - boxes_a[:, 2]))
    gap_y = np.maximum(0.0, np.maximum(boxes_a[:, 1] - boxes_b[:, 3], boxes_b[:, 1] - boxes_a[:, 3]))
    return np.hypot(gap_x, gap_y)


def _boxes(x: FloatArray, y: FloatArray) -> FloatArray:
    """(N, 4) bounding boxes (min_x, min_y, max_x, max_y) of point sets given as contiguous (N, n)
    x and y planes (reducing contiguous rows is much faster than axis 1 of (N, n, 2))."""
    return np.stack([x.min(axis=1), y.min(axis=1), x.max(axis=1), y.max(axis=1)], axis=1)


def nearest_gt(pred_points: FloatArray, pred_group: IntArray, gt_points: FloatArray, gt_group: IntArray,
               cutoff: float, pair_filter: Callable[[IntArray, IntArray], NDArray[np.bool_]] | None = None,
               ) -> tuple[FloatArray, IntArray]:
    """Each prediction's nearest GT of its group by chamfer distance, where that distance <= cutoff.

    Returns (distance, gt index); (inf, -1) where no GT of the group is within `cutoff`. Ties go
    to the lower GT index. `pair_filter(pair_pred, pair_gt) -> bool mask` (optional) excludes
    candidate pairs, as the MapTR buffer pre-filter does.
    """
    pred_points = np.ascontiguousarray(pred_points, dtype=np.float64)
    gt_points = np.ascontiguousarray(gt_points, dtype=np.float64)
    if pred_points.shape[1:] != gt_points.shape[1:]:
        # the kernel's sum / (n + m) is MapTracker's (mean + mean) / 2 only for equal point counts
        raise ValueError(f"predictions {pred_points.shape[1:]} and GT {gt_points.shape[1:]} must be resampled to "
                         "the same number of points")
    n_pred = len(pred_points)
    out_dist = np.full(n_pred, np.inf)
    out_gt = np.full(n_pred, -1, dtype=np.int64)
    if n_pred == 0 or len(gt_points) == 0:
        return out_dist, out_gt
    pair_pred, pair_gt = candidate_pairs(pred_group, gt_group)
    pred_x, pred_y = np.ascontiguousarray(pred_points[..., 0]), np.ascontiguousarray(pred_points[..., 1])
    gt_x, gt_y = np.ascontiguousarray(gt_points[..., 0]), np.ascontiguousarray(gt_points[..., 1])
    pred_boxes, gt_boxes = _boxes(pred_x, pred_y), _boxes(gt_x, gt_y)
    keep = bbox_gap(pred_boxes[pair_pred], gt_boxes[pair_gt]) <= cutoff
    pair_pred, pair_gt = pair_pred[keep], pair_gt[keep]
    if pair_filter is not None and len(pair_pred):
        allowed = np.asarray(pair_filter(pair_pred, pair_gt), dtype=bool)
        pair_pred, pair_gt = pair_pred[allowed], pair_gt[allowed]
    offsets = np.concatenate([[0], np.cumsum(np.bincount(pair_pred, minlength=n_pred))]).astype(np.int64)
    _nearest_kernel(pred_x, pred_y, pred_boxes, gt_x, gt_y, gt_boxes, offsets, pair_gt, float(cutoff),
                    out_dist, out_gt)
    return out_dist, out_gt
