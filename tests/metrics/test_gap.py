"""GAP (GlobalMapNet's scene_eval.py): hand-worked cases and an independent re-implementation of
its documented algorithm, written literally (shapely interpolation, scipy cdist, Python loops,
its AP loop), that our vectorised code must match to 1e-6."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from scipy.spatial.distance import cdist

from histrackmap.metrics.gap import GapRecords, clip_gt, gap_records, gap_thresholds, summarise
from histrackmap.types import ROI_100X50, ROI_60X30

THRESHOLDS = (0.5, 1.0, 1.5)


def _reference_interp(vector, num_pts=200):
    line = shapely.LineString(vector)
    distances = np.linspace(0, line.length, num_pts)
    return np.array([list(line.interpolate(d).coords) for d in distances]).squeeze()


def _reference_ap(recalls, precisions):
    mrec = np.hstack(([0.0], recalls, [1.0]))
    mpre = np.hstack(([0.0], precisions, [0.0]))
    for i in range(len(mpre) - 1, 0, -1):
        mpre[i - 1] = max(mpre[i - 1], mpre[i])
    ind = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[ind + 1] - mrec[ind]) * mpre[ind + 1]))


def _reference_match(preds, scores, gts, thresholds):
    n_pred, n_gt = len(preds), len(gts)
    if n_gt == 0:
        return [(np.zeros(n_pred), np.ones(n_pred)) for _ in thresholds]
    if n_pred == 0:
        return [(np.zeros(0), np.zeros(0)) for _ in thresholds]
    p = [_reference_interp(v) for v in preds]
    g = [_reference_interp(v) for v in gts]
    matrix = np.zeros((n_pred, n_gt))
    for i in range(n_pred):
        for j in range(n_gt):
            d = cdist(p[i], g[j])
            matrix[i, j] = (d.min(-1).sum() / len(p[i]) + d.min(-2).sum() / len(g[j])) / 2
    matrix_min, matrix_argmin = matrix.min(axis=1), matrix.argmin(axis=1)
    out = []
    for thr in thresholds:
        tp, fp = np.zeros(n_pred), np.zeros(n_pred)
        covered = np.zeros(n_gt, dtype=bool)
        for i in np.argsort(-np.asarray(scores)):
            if matrix_min[i] <= thr and not covered[matrix_argmin[i]]:
                covered[matrix_argmin[i]] = True
                tp[i] = 1
            else:
                fp[i] = 1
        out.append((tp, fp))
    return out


def _reference_gap(maps, thresholds):
    """maps: [(pred lines, scores, gt lines, region)] of one class -> AP per threshold."""
    per_map, n_gts = [], 0
    for preds, scores, gts, region in maps:
        cut = []
        for gt in gts:
            piece = region.intersection(shapely.LineString(gt))
            if not piece.is_empty:
                if piece.geom_type == "MultiLineString":
                    cut += [list(s.coords) for s in piece.geoms]
                else:
                    cut.append(list(piece.coords))
        n_gts += len(cut)
        per_map.append((_reference_match(preds, scores, cut, thresholds), np.asarray(scores, dtype=float)))
    aps = []
    for t in range(len(thresholds)):
        rows = np.vstack([np.c_[m[t][0], m[t][1], s] for m, s in per_map])
        order = np.argsort(-rows[:, -1])
        tp, fp = np.cumsum(rows[order, 0]), np.cumsum(rows[order, 1])
        eps = np.finfo(np.float32).eps
        aps.append(_reference_ap(tp / np.maximum(n_gts, eps), tp / np.maximum(tp + fp, eps)))
    return aps


def test_hand_worked_thresholds() -> None:
    gt = [np.array([[0.0, 0.0], [10.0, 0.0]])]
    exact = gap_records([gt[0]], np.array([0.9]), gt, THRESHOLDS)
    assert exact.ap_per_threshold() == [1.0, 1.0, 1.0]
    shifted = gap_records([gt[0] + [0.0, 0.7]], np.array([0.9]), gt, THRESHOLDS)  # chamfer 0.7
    assert shifted.ap_per_threshold() == [0.0, 1.0, 1.0] and shifted.ap() == pytest.approx(2 / 3)
    # the nearest GT only: a second prediction on an already covered GT is a false positive
    twice = gap_records([gt[0], gt[0]], np.array([0.9, 0.8]), gt, THRESHOLDS)
    assert twice.fp[:, 0].tolist() == [0.0, 1.0] and twice.ap() == 1.0
    assert gap_thresholds(ROI_60X30) == (0.5, 1.0, 1.5) and gap_thresholds(ROI_100X50) == (1.0, 1.5, 2.0)


def test_gt_is_cut_to_the_driven_area() -> None:
    area = shapely.union_all([shapely.box(0, -5, 10, 5), shapely.box(20, -5, 30, 5)])
    pieces = clip_gt([np.array([[-5.0, 0.0], [35.0, 0.0]])], area)
    assert [p[:, 0].tolist() for p in pieces] == [[0.0, 10.0], [20.0, 30.0]]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_an_independent_reading_of_scene_eval(seed: int) -> None:
    rng = np.random.default_rng(seed)
    maps = []
    for _ in range(3):
        gts = []
        for _ in range(int(rng.integers(3, 8))):
            start = rng.uniform(-40, 40, 2)
            steps = rng.normal(0, 1, (int(rng.integers(2, 6)), 2)) * 6 + rng.uniform(-4, 4, 2)
            gts.append(np.concatenate([start[None], start + np.cumsum(steps, axis=0)]))
        preds = [g + rng.normal(0, rng.uniform(0.05, 1.2), g.shape) for g in gts if rng.random() < 0.8]
        preds += [rng.uniform(-40, 40, (int(rng.integers(2, 5)), 2)) for _ in range(int(rng.integers(0, 4)))]
        scores = rng.uniform(0, 1, len(preds))
        boxes = [shapely.affinity.rotate(shapely.box(x - 30, y - 15, x + 30, y + 15), float(rng.uniform(0, 180)))
                 for x, y in rng.uniform(-30, 30, (3, 2))]
        maps.append((preds, scores, gts, shapely.union_all(boxes)))
    expected = _reference_gap(maps, THRESHOLDS)
    ours = GapRecords.pool([gap_records(p, s, clip_gt(g, r), THRESHOLDS) for p, s, g, r in maps])
    np.testing.assert_allclose(ours.ap_per_threshold(), expected, atol=1e-6)
    assert 0.0 < np.mean(expected) < 1.0  # a case with both hits and misses


def test_summary_skips_classes_without_gt() -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    per_class = [gap_records([line], np.array([0.5]), [], THRESHOLDS), gap_records([line], np.array([0.5]), [line], THRESHOLDS),
                 gap_records([], np.zeros(0), [line], THRESHOLDS)]
    summary = summarise(per_class)
    assert summary["GAP_ped_crossing"] is None and summary["GAP_divider"] == 1.0 and summary["GAP_boundary"] == 0.0
    assert summary["mGAP"] == 0.5
