"""GlobalMapNet's match cost between two sets of polylines, and the per-class Hungarian match.

Two-way mean point-to-line distance (GlobalMapNet `map_utils/functional/matching.py`,
`chamfer_distance_match(one_way=False)`): each line resampled to n points evenly by arc length;
d(a -> b) = mean over a's points of their distance to the polyline b; the cost is
min(d(a -> b), d(b -> a)), so a short element lying on a long one costs ~0. Pairs whose bounding
boxes are farther apart than the threshold are not evaluated (cost inf): they cannot match.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from histrackmap.geometry.polyline import resample_polylines
from histrackmap.metrics.gmap import directed_cost

FloatArray = NDArray[np.float64]
_FAR = 1e12  # stands in for inf in the assignment (scipy refuses infeasible rows)


def two_way_cost(lines_a: list[FloatArray], lines_b: list[FloatArray], n_points: int, cutoff: float) -> FloatArray:
    """(len(a), len(b)) two-way mean point-to-line distance; inf where it exceeds `cutoff`."""
    if not lines_a or not lines_b:
        return np.full((len(lines_a), len(lines_b)), np.inf)
    points_a = list(resample_polylines(lines_a, n_points))
    points_b = list(resample_polylines(lines_b, n_points))
    a_to_b = directed_cost(points_a, lines_b, cutoff).T  # directed_cost(q, v)[i, j]: q_j's points to line v_i
    b_to_a = directed_cost(points_b, lines_a, cutoff)
    return np.minimum(a_to_b, b_to_a)


def hungarian_pairs(cost: FloatArray, threshold: float) -> list[tuple[int, int]]:
    """Minimum-cost one-to-one assignment; the pairs whose cost is <= threshold, by row."""
    if cost.size == 0 or not np.isfinite(cost).any():
        return []
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, _FAR))
    return [(int(r), int(c)) for r, c in zip(rows, cols) if cost[r, c] <= threshold]
