"""Average precision, "area" mode, exactly as MapTR / MapTracker integrate it (docs/metrics.md)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

_EPS = float(np.finfo(np.float32).eps)  # MapTracker's guard against 0 / 0


def average_precision(recalls: NDArray[np.float64], precisions: NDArray[np.float64]) -> float:
    """Area under the precision envelope: recall padded with 0 and 1, precision with 0 and 0; the
    precision made non-increasing from the right; sum over the points where recall changes of
    delta-recall x envelope precision at the right end of the step."""
    mrec = np.concatenate([[0.0], np.asarray(recalls, dtype=np.float64), [1.0]])
    mpre = np.concatenate([[0.0], np.asarray(precisions, dtype=np.float64), [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def ranking(scores: NDArray[np.floating]) -> NDArray[np.int64]:
    """Indices by descending score; ties keep their input order (stable)."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")


def ap_from_records(scores: NDArray[np.floating], tp: NDArray[np.floating], fp: NDArray[np.floating],
                    n_gt: int) -> float | None:
    """AP of match records pooled in the given order. `tp` may count several GTs per record (G-mAP).

    None when there is no ground truth (undefined, skipped in means); 0.0 when there is ground
    truth but no record.
    """
    if n_gt <= 0:
        return None
    order = ranking(scores)
    cum_tp = np.cumsum(np.asarray(tp, dtype=np.float64)[order])
    cum_fp = np.cumsum(np.asarray(fp, dtype=np.float64)[order])
    recalls = cum_tp / max(float(n_gt), _EPS)
    precisions = cum_tp / np.maximum(cum_tp + cum_fp, _EPS)
    return average_precision(recalls, precisions)


def mean_defined(values: list[float | None]) -> float | None:
    """Mean of the values that are not None; None when all are None."""
    defined = [v for v in values if v is not None]
    return float(np.mean(defined)) if defined else None
