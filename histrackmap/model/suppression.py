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
    distance = chamfer_matrix(points_m[torch.as_tensor(order, device=points_m.device)],
                              points_m[torch.as_tensor(order, device=points_m.device)]).cpu().numpy()
    close = (distance < threshold_m) & (classes[:, None] == classes[None, :])
    kept = np.zeros(len(order), dtype=bool)
    for rank in range(len(order)):
        if close[rank, :rank][kept[:rank]].any():
            suppressed[order[rank]] = True
        else:
            kept[rank] = True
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
    distance = chamfer_matrix(points_m[torch.as_tensor(newborn, device=device)],
                              points_m[torch.as_tensor(ended, device=device)]).cpu().numpy()
    classes = np.asarray(class_ids, dtype=np.int64)
    distance[classes[newborn][:, None] != classes[ended][None, :]] = np.inf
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


__all__ = ["SUPPRESSED_SCORE_FACTOR", "chamfer_matrix", "duplicates", "inherited_tracks", "priority_order", "rescored"]
