"""Vectorised polyline operations: arc length resampling, single and batched."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def resample_polyline(points_xy: FloatArray, num_points: int) -> FloatArray:
    """`num_points` points evenly spaced by arc length along the polyline (first and last kept).

    A polyline of zero length gives `num_points` copies of its first point.
    """
    return resample_polylines([points_xy], num_points)[0]


def resample_polylines(polylines: list[FloatArray], num_points: int) -> FloatArray:
    """Resample many polylines at once; returns (len(polylines), num_points, 2).

    One pass over all vertices: segment lengths, cumulative arc length per polyline, and one
    `searchsorted` over the concatenated (offset) arc lengths. No Python loop over points.
    """
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}")
    count = len(polylines)
    if count == 0:
        return np.zeros((0, num_points, 2))
    lengths = np.fromiter((len(p) for p in polylines), dtype=np.int64, count=count)
    if np.any(lengths < 1):
        raise ValueError("every polyline needs at least one point")
    flat = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines], axis=0)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    owner = np.repeat(np.arange(count), lengths)

    seg = np.linalg.norm(np.diff(flat, axis=0), axis=1)
    # Zero the segments that join one polyline to the next.
    is_first = np.zeros(len(flat), dtype=bool)
    is_first[starts] = True
    seg = np.where(is_first[1:], 0.0, seg)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    cum_local = cum - cum[starts][owner]  # arc length from each polyline's start
    total = cum_local[starts + lengths - 1]

    # Make the arc length strictly increasing across polylines so one searchsorted serves all.
    span = np.maximum(total, 0.0) + 1.0
    base = np.concatenate([[0.0], np.cumsum(span)[:-1]])
    key = cum_local + base[owner]

    fractions = np.linspace(0.0, 1.0, num_points)
    targets_local = total[:, None] * fractions[None, :]
    targets = targets_local + base[:, None]
    idx = np.searchsorted(key, targets.ravel(), side="right") - 1
    last = (starts + lengths - 1)[:, None]
    idx = np.clip(idx.reshape(count, num_points), starts[:, None], np.maximum(last - 1, starts[:, None]))
    nxt = np.minimum(idx + 1, last)
    seg_len = cum_local[nxt] - cum_local[idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(seg_len > 0, (targets_local - cum_local[idx]) / seg_len, 0.0)
    t = np.clip(t, 0.0, 1.0)[..., None]
    out = flat[idx] * (1.0 - t) + flat[nxt] * t
    out[:, 0] = flat[starts]
    out[:, -1] = flat[starts + lengths - 1]
    return out


def polyline_length(points_xy: FloatArray) -> float:
    """Total arc length of a polyline."""
    points_xy = np.asarray(points_xy, dtype=np.float64)
    return float(np.linalg.norm(np.diff(points_xy, axis=0), axis=1).sum())
