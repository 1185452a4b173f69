"""Duplicate suppression of decoded queries (issue 25): one map element, one track.

A re-detected instance would otherwise become a second track (a detection query firing on an element
a track already follows), and two tracks that converge onto the same element would both carry on:
both are false positives of mAP at a high rank and split the element's track for C-mAP.

`duplicates(points, class_ids, order, threshold_m)` walks the queries in priority `order` (greedy
NMS): a query is a duplicate when an earlier, not suppressed query of the same class lies within
`threshold_m` chamfer distance (metres, the metrics' definition: the mean of the two directed mean
nearest-point distances). Who comes first (`priority_order`): the queries the network keeps (track
queries continued, by score, then newborn detections, by score), then the others by score. So a
newborn that re-detects a continued track is not born, the weaker of two converging tracks ends, and
every other query that repeats a kept one is ranked below the kept ones by `rescored` (its score
times `SUPPRESSED_SCORE_FACTOR`), as a detector's NMS does for mAP.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

SUPPRESSED_SCORE_FACTOR = 0.1
"""A suppressed query's output score is its score times this (below tau_det for any score <= 1)."""


def chamfer_matrix(points_a: Tensor, points_b: Tensor) -> Tensor:
    """(N, M) chamfer distances between (N, P, 2) and (M, P', 2) polylines (same units as the points)."""
    count_a, count_b = points_a.shape[0], points_b.shape[0]
    if count_a == 0 or count_b == 0:
        return points_a.new_zeros((count_a, count_b))
    num_a, num_b = points_a.shape[1], points_b.shape[1]
    distance = torch.cdist(points_a.reshape(-1, 2).double(), points_b.reshape(-1, 2).double())
    distance = distance.view(count_a, num_a, count_b, num_b)
    a_to_b = distance.amin(dim=3).mean(dim=1)  # (N, M): each point of a to its nearest of b
    b_to_a = distance.amin(dim=1).mean(dim=2)  # (N, M): each point of b to its nearest of a
    return (0.5 * (a_to_b + b_to_a)).to(points_a.dtype)


def chamfer_pairs(points_a: Tensor, points_b: Tensor) -> Tensor:
    """(K,) chamfer distances between the pairs (points_a[k], points_b[k]) of (K, P, 2) and (K, P', 2)
    polylines, in float64 (the same definition as `chamfer_matrix`, pair by pair)."""
    if points_a.shape[0] == 0:
        return points_a.new_zeros((0,), dtype=torch.float64)
    a, b = points_a.double(), points_b.double()
    distance = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")  # (K, P, P')
    return 0.5 * (distance.amin(dim=2).mean(dim=1) + distance.amin(dim=1).mean(dim=1))


def _candidates(points_a: Tensor, points_b: Tensor, classes_a: NDArray[np.int64], classes_b: NDArray[np.int64],
                threshold_m: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The (rows, cols) of the pairs that can lie within `threshold_m` chamfer distance: same class,
    and the lower bound 0.5 (mean distance of a's points to b's bounding box + the converse) below
    the threshold (a point's nearest point of b is no nearer than b's box, and the box gap is no
    more than that: both tests are exact)."""
    a, b = points_a.detach().double().cpu().numpy(), points_b.detach().double().cpu().numpy()
    low_a, high_a, low_b, high_b = a.min(axis=1), a.max(axis=1), b.min(axis=1), b.max(axis=1)
    gap = np.maximum(0.0, np.maximum(low_a[:, None, :] - high_b[None, :, :], low_b[None, :, :] - high_a[:, None, :]))
    rows, cols = np.nonzero((classes_a[:, None] == classes_b[None, :])
                            & (gap[..., 0] ** 2 + gap[..., 1] ** 2 < threshold_m ** 2))

    def to_box(points: NDArray[np.float64], low: NDArray[np.float64], high: NDArray[np.float64]) -> NDArray[np.float64]:
        outside = np.maximum(0.0, np.maximum(low[:, None, :] - points, points - high[:, None, :]))  # (K, P, 2)
        return np.hypot(outside[..., 0], outside[..., 1]).mean(axis=-1)

    bound = 0.5 * (to_box(a[rows], low_b[cols], high_b[cols]) + to_box(b[cols], low_a[rows], high_a[rows]))
    keep = bound < threshold_m
    return rows[keep], cols[keep]


def close_pairs(points_a: Tensor, points_b: Tensor, classes_a: NDArray[np.int64], classes_b: NDArray[np.int64],
                threshold_m: float) -> NDArray[np.float64]:
    """(N, M) chamfer distances of the same-class pairs that can lie within `threshold_m`, +inf for
    the others (never within it). Only those pairs are computed: a frame's 100+ queries of three
    classes spread over the ROI have few close pairs, where all pairs of all points cost ~25 ms."""
    distance = np.full((points_a.shape[0], points_b.shape[0]), np.inf)
    rows, cols = _candidates(points_a, points_b, classes_a, classes_b, threshold_m)
    if len(rows):
        device = points_a.device
        pairs = chamfer_pairs(points_a[torch.as_tensor(rows, device=device)],
                              points_b[torch.as_tensor(cols, device=device)])
        distance[rows, cols] = pairs.cpu().numpy()
    return distance


def duplicates(points_m: Tensor, class_ids: NDArray[np.integer], order: NDArray[np.integer],
               threshold_m: float) -> NDArray[np.bool_]:
    """(Q,) True for each query of `order` that repeats an earlier kept query of its class.

    `points_m` (Q, P, 2) metres, `class_ids` (Q,), `order` the indices of the queries to walk, first
    first (queries not in it are never suppressed and suppress nothing). `threshold_m` <= 0: none.
    """
    count = points_m.shape[0]
    suppressed = np.zeros(count, dtype=bool)
    order = np.asarray(order, dtype=np.int64).reshape(-1)
    if threshold_m <= 0 or len(order) < 2:
        return suppressed
    classes = np.asarray(class_ids, dtype=np.int64).reshape(count)[order]
    walked = points_m[torch.as_tensor(order, device=points_m.device)]
    close = close_pairs(walked, walked, classes, classes, threshold_m) < threshold_m
    np.fill_diagonal(close, False)
    kept = np.ones(len(order), dtype=bool)
    for rank in np.nonzero(close.any(axis=1))[0]:  # ascending: a query with no close pair stays kept
        if close[rank, :rank][kept[:rank]].any():
            kept[rank] = False
            suppressed[order[rank]] = True
    return suppressed


def priority_order(scores: NDArray[np.floating], num_detection: int, keep_detection: NDArray[np.bool_],
                   keep_track: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Every query (detection first, then tracks): continued tracks by score, then newborn detections
    by score, then the others by score (stable: ties keep the lower index)."""
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    group = np.full(len(scores), 2, dtype=np.int64)
    group[:num_detection][np.asarray(keep_detection, dtype=bool)] = 1
    group[num_detection:][np.asarray(keep_track, dtype=bool)] = 0
    return np.lexsort((-scores, group)).astype(np.int64)


def inherited_tracks(points_m: Tensor, class_ids: NDArray[np.integer], scores: NDArray[np.floating],
                     newborn: NDArray[np.int64], ended: NDArray[np.int64], threshold_m: float) -> NDArray[np.int64]:
    """Per newborn (query index in `newborn`), the query index of the ended track it continues, -1 for none.

    A track that ends this frame (its score fell below tau_track, or it was suppressed) while a newborn
    of its class lies within `threshold_m` chamfer distance of the track's decoded polyline was
    re-detected, not lost: the newborn carries the track's id on (tracks that split merge again).
    Newborns choose by score, nearest ended track first; each ended track is continued once.
    """
    out = np.full(len(newborn), -1, dtype=np.int64)
    if threshold_m <= 0 or len(newborn) == 0 or len(ended) == 0:
        return out
    device = points_m.device
    classes = np.asarray(class_ids, dtype=np.int64)
    distance = close_pairs(points_m[torch.as_tensor(newborn, device=device)],
                           points_m[torch.as_tensor(ended, device=device)], classes[newborn], classes[ended],
                           threshold_m)
    taken = np.zeros(len(ended), dtype=bool)
    for row in np.argsort(-np.asarray(scores, dtype=np.float64)[newborn], kind="stable"):
        candidates = np.where(taken, np.inf, distance[row])
        best = int(np.argmin(candidates))
        if candidates[best] < threshold_m:
            out[row], taken[best] = ended[best], True
    return out


def rescored(scores: NDArray[np.floating], suppressed: NDArray[np.bool_]) -> NDArray[np.float32]:
    """The output scores: a suppressed query's times `SUPPRESSED_SCORE_FACTOR`."""
    out = np.asarray(scores, dtype=np.float32).copy()
    out[np.asarray(suppressed, dtype=bool)] *= SUPPRESSED_SCORE_FACTOR
    return out


__all__ = ["SUPPRESSED_SCORE_FACTOR", "chamfer_matrix", "chamfer_pairs", "close_pairs", "duplicates", "inherited_tracks", "priority_order", "rescored"]
