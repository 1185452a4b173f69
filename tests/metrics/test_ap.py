"""AP integration and the chamfer search, by hand and against plain numpy."""

from __future__ import annotations

import numpy as np
import pytest

from histrackmap.metrics.ap import ap_from_records, average_precision, mean_defined
from histrackmap.metrics.chamfer import candidate_pairs, chamfer_matrix, nearest_gt


def test_ap_by_hand():
    # T F T, N_gt 4: recall .25 .25 .5, precision 1 .5 .667 -> .25 * 1 + .25 * 2/3
    assert ap_from_records(np.array([0.9, 0.8, 0.7]), np.array([1, 0, 1]), np.array([0, 1, 0]), 4) == \
        pytest.approx(0.25 + 0.25 * 2 / 3, abs=1e-12)
    # the envelope lifts an early low precision: F T T, N_gt 2 -> (.5 + .5) * 2/3
    assert ap_from_records(np.array([3.0, 2.0, 1.0]), np.array([0, 1, 1]), np.array([1, 0, 0]), 2) == \
        pytest.approx(2 / 3, abs=1e-12)


def test_ap_ties_keep_record_order():
    """Equal scores keep their order: F, T, T -> 2/3; the same records in the order T, F, T -> 5/6."""
    score = np.array([0.9, 0.9, 0.8])
    assert ap_from_records(score, np.array([0, 1, 1]), np.array([1, 0, 0]), 2) == pytest.approx(2 / 3)
    assert ap_from_records(score, np.array([1, 0, 1]), np.array([0, 1, 0]), 2) == pytest.approx(5 / 6)


def test_ap_empty_and_undefined():
    assert ap_from_records(np.zeros(0), np.zeros(0), np.zeros(0), 3) == 0.0  # GT, no predictions
    assert ap_from_records(np.array([0.5]), np.array([0.0]), np.array([1.0]), 0) is None  # no GT
    assert mean_defined([None, 0.5, 1.0]) == 0.75 and mean_defined([None, None]) is None
    assert average_precision(np.array([1.0]), np.array([1.0])) == 1.0


def test_chamfer_by_hand():
    a = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    b = np.array([[[0.0, 3.0], [1.0, 3.0]], [[0.0, 0.0], [5.0, 0.0]]])
    # parallel at 3 m: 3; second: a->b mins 0, 1 (mean .5); b->a mins 0, 4 (mean 2) -> 1.25
    np.testing.assert_allclose(chamfer_matrix(a, b), [[3.0, 1.25]])


def test_candidate_pairs_group_and_order():
    pair_pred, pair_gt = candidate_pairs(np.array([1, 0, 1]), np.array([1, 1, 0, 2]))
    assert list(zip(pair_pred, pair_gt)) == [(0, 0), (0, 1), (1, 2), (2, 0), (2, 1)]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_nearest_gt_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    n_gt, n_pred, n = 12, 40, 200
    walk = np.cumsum(rng.normal(0, 0.15, (n_gt, n, 2)), axis=1) + rng.uniform(-20, 20, (n_gt, 1, 2))
    pred = walk[rng.integers(0, n_gt, n_pred)] + rng.normal(0, 0.8, (n_pred, 1, 2)) + rng.normal(0, 0.05, (n_pred, n, 2))
    pred_group, gt_group = rng.integers(0, 3, n_pred), rng.integers(0, 3, n_gt)
    dist, nearest = nearest_gt(pred, pred_group, walk, gt_group, cutoff=1.5)
    full = chamfer_matrix(pred, walk)
    full[pred_group[:, None] != gt_group[None, :]] = np.inf
    expected = full.min(axis=1)
    within = expected <= 1.5
    assert within.sum() > 5
    np.testing.assert_allclose(dist[within], expected[within], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(nearest[within], full.argmin(axis=1)[within])
    assert np.all(np.isinf(dist[~within])) and np.all(nearest[~within] == -1)


def test_nearest_gt_tie_goes_to_lower_index():
    gt = np.stack([np.stack([np.linspace(0, 10, 200), np.full(200, y)], axis=1) for y in (1.0, -1.0, 1.0)])
    pred = np.stack([np.linspace(0, 10, 200), np.zeros(200)], axis=1)[None]
    dist, nearest = nearest_gt(pred, np.zeros(1, dtype=np.int64), gt, np.zeros(3, dtype=np.int64), cutoff=1.5)
    assert nearest[0] == 0 and dist[0] == pytest.approx(1.0)
    dist, nearest = nearest_gt(pred, np.zeros(1, dtype=np.int64), gt[1:], np.zeros(2, dtype=np.int64), cutoff=1.0)
    assert nearest[0] == 0 and dist[0] == pytest.approx(1.0)  # exactly at the cutoff is kept


def test_nearest_gt_refuses_unequal_point_counts():
    # sum / (n + m) is the chamfer of docs/metrics.md only when both sides have the same count
    pred = np.zeros((1, 3, 2))
    gt = np.zeros((1, 4, 2))
    with pytest.raises(ValueError, match="same number of points"):
        nearest_gt(pred, np.zeros(1, dtype=np.int64), gt, np.zeros(1, dtype=np.int64), cutoff=1.0)
