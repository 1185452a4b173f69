"""mAP and C-mAP: hand-worked cases, and a literal loop-by-loop re-implementation of the protocol
(shapely interpolation, scipy distances, per-frame loops) as an independent check."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from shapely.geometry import LineString

from histrackmap.metrics import MetricsConfig, evaluate_scene
from histrackmap.types import ROI_100X50


def line(x0, y0, x1, y1, n=2):  # noqa: ANN001, ANN201
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=1)


MAP_ONLY = MetricsConfig(metrics=("map",))
VECTOR = MetricsConfig(metrics=("map", "cmap"))


# ---- hand-worked cases ------------------------------------------------------------------------

def test_three_frames_with_duplicate_and_gt_free_frame(tables):
    """Dividers: frame 0 has GT D1 and two identical predictions 0.3 m off (0.9 and 0.8): the
    first is a TP, the duplicate finds its nearest GT taken -> FP. Frame 1 has D2 and D3; a
    prediction 0.7 m from D3 (0.7): FP at 0.5, TP at 1.0 and 1.5. Frame 2 has no divider GT: its
    prediction (0.6) is an FP. N_gt = 3.
    tau 0.5: T F F F -> AP = 1/3. tau 1.0 / 1.5: T F T F -> recall 1/3, 1/3, 2/3, 2/3, precision
    1, 1/2, 2/3, 1/2 -> AP = 1/3 * 1 + 1/3 * 2/3 = 5/9. AP_div = (1/3 + 5/9 + 5/9) / 3 = 13/27.
    No ped crossing GT -> AP None; boundary GT without predictions -> AP 0; mAP = 13/54."""
    frames = tables.frames(3)
    gt = tables.gt([(0, 1, line(-10, 0, 10, 0)), (1, 1, line(-10, 0, 10, 0)), (1, 1, line(-10, 5, 10, 5)),
                    (2, 2, line(-20, -10, 20, -10))])
    pred = tables.pred([(0, 1, 0.9, line(-10, 0.3, 10, 0.3)), (0, 1, 0.8, line(-10, 0.3, 10, 0.3)),
                        (1, 1, 0.7, line(-10, 4.3, 10, 4.3)), (2, 1, 0.6, line(-10, 0, 10, 0))])
    result = evaluate_scene(frames, gt, pred, None, MAP_ONLY).records["map"]
    div = result.classes[1]
    assert div.ap_per_threshold() == pytest.approx([1 / 3, 5 / 9, 5 / 9], abs=1e-12)
    assert div.ap() == pytest.approx(13 / 27, abs=1e-12)
    assert div.n_gt == 3 and len(div) == 4
    np.testing.assert_array_equal(div.tp, [[1, 1, 1], [0, 0, 0], [0, 1, 1], [0, 0, 0]])
    assert result.classes[0].ap() is None and result.classes[0].ap_per_threshold() == [None] * 3
    assert result.classes[2].ap() == 0.0
    assert result.mean_ap() == pytest.approx(13 / 54, abs=1e-12)


def test_nearest_gt_only_no_fallback(tables):
    """Two GTs 1.2 m apart; P1 (0.9) sits on G1; P2 (0.8) is 0.4 m from G1 and 0.8 m from G2. P2's
    nearest is G1, already taken -> FP at every threshold although G2 is within 1.0 and 1.5."""
    frames = tables.frames(1)
    gt = tables.gt([(0, 1, line(-10, 0, 10, 0)), (0, 1, line(-10, 1.2, 10, 1.2))])
    pred = tables.pred([(0, 1, 0.9, line(-10, 0, 10, 0)), (0, 1, 0.8, line(-10, 0.4, 10, 0.4))])
    div = evaluate_scene(frames, gt, pred, None, MAP_ONLY).records["map"].classes[1]
    np.testing.assert_array_equal(div.tp, [[1, 1, 1], [0, 0, 0]])
    assert div.ap_per_threshold() == pytest.approx([0.5, 0.5, 0.5])


def test_equal_scores_first_row_wins(tables):
    """Two identical predictions of equal score on one GT: the first row is the TP (stable)."""
    frames = tables.frames(1)
    gt = tables.gt([(0, 2, line(-10, 0, 10, 0))])
    pred = tables.pred([(0, 2, 0.5, line(-10, 0.1, 10, 0.1)), (0, 2, 0.5, line(-10, 0.1, 10, 0.1))])
    bou = evaluate_scene(frames, gt, pred, None, MAP_ONLY).records["map"].classes[2]
    np.testing.assert_array_equal(bou.tp[:, 0], [1, 0])
    assert bou.ap() == pytest.approx(1.0)


def test_cmap_id_switch(tables):
    """One divider GT track over 5 frames (frame 4 has no GT). Prediction track A matches in frames
    0 (0.9) and 1 (0.8); track B takes over in frames 2 (0.95) and 3 (0.6); A again in frame 4
    (0.5, no GT there). mAP: B .95 T, A .9 T, A .8 T, B .6 T, A .5 F -> AP 1 at every threshold.
    C-mAP: A owns the GT track (first seen, frame 0); B's TPs become FP; frame 4 has no GT so it
    does not count: F(.95) T(.9) T(.8) F(.6) with N_gt 4 -> recall 0, 1/4, 1/2, 1/2 and precision
    0, 1/2, 2/3, 1/2 -> envelope 2/3 -> AP = 1/4 * 2/3 + 1/4 * 2/3 = 1/3. C-mAP < mAP by 2/3."""
    frames = tables.frames(5)
    gt = tables.gt([(f, 1, line(-10, 0, 10, 0), 7) for f in range(4)])
    pred = tables.pred([(0, 1, 0.9, line(-10, 0, 10, 0), 1), (1, 1, 0.8, line(-10, 0, 10, 0), 1),
                        (2, 1, 0.95, line(-10, 0, 10, 0), 2), (3, 1, 0.6, line(-10, 0, 10, 0), 2),
                        (4, 1, 0.5, line(-10, 0, 10, 0), 1)])
    result = evaluate_scene(frames, gt, pred, None, VECTOR)
    assert result.records["map"].classes[1].ap_per_threshold() == pytest.approx([1.0] * 3)
    cdiv = result.records["cmap"].classes[1]
    assert len(cdiv) == 4  # frame 4 dropped
    assert cdiv.ap_per_threshold() == pytest.approx([1 / 3] * 3, abs=1e-12)
    assert result.records["map"].mean_ap() - result.records["cmap"].mean_ap() == pytest.approx(2 / 3, abs=1e-12)


def test_cmap_derives_ids_and_scores_only_tracked_predictions(tables):
    """No track ids at all: GT ids and prediction ids are derived (MapTracker's tools). The 0.3
    prediction is not tracked (score <= 0.4), so C-mAP does not score it: 2 TPs of 3 GT -> 2/3,
    while mAP counts it -> 1."""
    frames = tables.frames(3)
    gt = tables.gt([(f, 1, line(-10, 0, 10, 0)) for f in range(3)])
    pred = tables.pred([(0, 1, 0.9, line(-10, 0, 10, 0)), (1, 1, 0.8, line(-10, 0, 10, 0)),
                        (2, 1, 0.3, line(-10, 0, 10, 0))])
    result = evaluate_scene(frames, gt, pred, None, VECTOR)
    assert result.records["map"].classes[1].ap() == pytest.approx(1.0)
    cdiv = result.records["cmap"].classes[1]
    assert len(cdiv) == 2 and list(cdiv.source_index) == [0, 1]
    assert cdiv.ap() == pytest.approx(2 / 3)


def test_empty_inputs(tables):
    """No predictions at all: classes with GT score 0, classes without GT are None."""
    frames = tables.frames(2)
    gt = tables.gt([(0, 1, line(-10, 0, 10, 0), 0)])
    result = evaluate_scene(frames, gt, tables.pred([]), None, VECTOR)
    for name in ("map", "cmap"):
        assert result.records[name].class_aps() == {"ped_crossing": None, "divider": 0.0, "boundary": None}
        assert result.records[name].mean_ap() == 0.0
    nothing = evaluate_scene(frames, tables.gt([]), tables.pred([]), None, VECTOR)
    assert nothing.records["map"].mean_ap() is None


def test_100x50_thresholds(tables):
    """A prediction 1.8 m off: FP at every 60x30 threshold, TP at 2.0 of the 100x50 table."""
    frames = tables.frames(1)
    gt = tables.gt([(0, 1, line(-10, 0, 10, 0))])
    pred = tables.pred([(0, 1, 0.9, line(-10, 1.8, 10, 1.8))])
    near = evaluate_scene(frames, gt, pred, None, MAP_ONLY).records["map"].classes[1]
    far = evaluate_scene(frames, gt, pred, None, MetricsConfig(roi=ROI_100X50, metrics=("map",))).records["map"]
    assert near.ap_per_threshold() == [0.0, 0.0, 0.0]
    assert far.classes[1].thresholds == (1.0, 1.5, 2.0)
    assert far.classes[1].ap_per_threshold() == pytest.approx([0.0, 0.0, 1.0])


def test_maptr_buffer_prefilter(tables):
    """Collinear lines end to end with a 0.5 m gap: chamfer = 1.0 m (mean of 0.5..1.5 both ways)
    -> TP at 1.0 under MapTracker's protocol; their 2 m flat-cap buffers do not meet -> never
    compared under MapTR's -> FP everywhere."""
    frames = tables.frames(1)
    gt = tables.gt([(0, 1, line(0, 0, 1, 0))])
    pred = tables.pred([(0, 1, 0.9, line(1.5, 0, 2.5, 0))])
    tracker = evaluate_scene(frames, gt, pred, None, MAP_ONLY).records["map"].classes[1]
    maptr = evaluate_scene(frames, gt, pred, None, MetricsConfig(metrics=("map",), protocol="maptr"))
    assert tracker.ap_per_threshold() == pytest.approx([0.0, 1.0, 1.0])
    assert maptr.records["map"].classes[1].ap_per_threshold() == [0.0, 0.0, 0.0]


def test_null_track_ids_are_untracked_detections_for_cmap_only(tables):
    """Two frames, one divider GT track. Rows: the track (id 1, score 0.9) in both frames, and an
    untracked duplicate (null id, score 0.95) in frame 1. mAP ranks all three rows: frame 1's
    duplicate takes the GT first, so the track's row there is an FP; C-mAP sees the track only -> 1.0 in "auto" and "never"; "never" with no id at all -> C-mAP 0."""
    frames = tables.frames(2)
    gt = tables.gt([(0, 1, line(-10, 0, 10, 0), 0), (1, 1, line(-10, 0, 10, 0), 0)])
    pred = tables.pred([(0, 1, 0.9, line(-10, 0, 10, 0), 1), (1, 1, 0.9, line(-10, 0, 10, 0), 1),
                        (1, 1, 0.95, line(-10, 0, 10, 0))])
    for mode in ("auto", "never"):
        result = evaluate_scene(frames, gt, pred, None, MetricsConfig(metrics=("map", "cmap"),
                                                                      cmap_derive_track_ids=mode))
        # mAP: ranked 0.95 (TP, frame 1), 0.9 (TP, frame 0), 0.9 (FP, frame 1): P = 1, 1, 2/3 at recall
        # 1/2, 1, 1 -> AP = 1/2 * 1 + 1/2 * 1 = 1.0 (the FP comes after full recall)
        assert result.records["map"].classes[1].ap_per_threshold() == pytest.approx([1.0, 1.0, 1.0])
        cmap = result.records["cmap"].classes[1]
        assert cmap.ap_per_threshold() == pytest.approx([1.0, 1.0, 1.0])
        assert len(cmap.score) == 2  # the two tracked rows only
    untracked = tables.pred([(0, 1, 0.9, line(-10, 0, 10, 0)), (1, 1, 0.9, line(-10, 0, 10, 0))])
    never = evaluate_scene(frames, gt, untracked, None, MetricsConfig(metrics=("cmap",), cmap_derive_track_ids="never"))
    assert never.records["cmap"].classes[1].ap_per_threshold() == [0.0, 0.0, 0.0]
    auto = evaluate_scene(frames, gt, untracked, None, MetricsConfig(metrics=("cmap",)))
    assert auto.records["cmap"].classes[1].ap_per_threshold() == pytest.approx([1.0, 1.0, 1.0])


# ---- literal re-implementation ------------------------------------------------------------------

def ref_interp(points, n):  # noqa: ANN001, ANN201
    geom = LineString(points)
    return np.array([geom.interpolate(d).coords[0] for d in np.linspace(0, geom.length, n)])


def ref_eval_gt(points):  # noqa: ANN001, ANN201
    return np.array(LineString(points).simplify(0.2, preserve_topology=True).coords)


def ref_chamfer(a, b):  # noqa: ANN001, ANN201
    d = cdist(a, b)
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def ref_frame_match(preds, scores, gts, tau):  # noqa: ANN001, ANN201
    """Per frame and class: by descending score (stable), nearest GT only."""
    tp = np.zeros(len(preds))
    nearest = [-1] * len(preds)
    if not gts:
        return tp, nearest
    covered = [False] * len(gts)
    for i in sorted(range(len(preds)), key=lambda k: -scores[k]):
        dists = [ref_chamfer(preds[i], g) for g in gts]
        j = int(np.argmin(dists))
        if dists[j] <= tau and not covered[j]:
            covered[j] = True
            tp[i] = 1
            nearest[i] = j
    return tp, nearest


def ref_ap(score, tp, n_gt):  # noqa: ANN001, ANN201
    order = sorted(range(len(score)), key=lambda k: -score[k])
    ctp = cfp = 0.0
    recalls, precisions = [], []
    for k in order:
        ctp += tp[k]
        cfp += 1 - tp[k]
        recalls.append(ctp / n_gt)
        precisions.append(ctp / max(ctp + cfp, np.finfo(np.float32).eps))
    mrec = [0.0] + recalls + [1.0]
    mpre = [0.0] + precisions + [0.0]
    for i in range(len(mpre) - 1, 0, -1):
        mpre[i - 1] = max(mpre[i - 1], mpre[i])
    return sum((mrec[i + 1] - mrec[i]) * mpre[i + 1] for i in range(len(mrec) - 1) if mrec[i + 1] != mrec[i])


def ref_scene(gt_rows, pred_rows, n_frames, thresholds, cmap):  # noqa: ANN001, ANN201
    """AP per class per threshold; gt_rows (frame, class, points, track), pred_rows (frame, class,
    score, points, track)."""
    out = {}
    for c in range(3):
        n_gt = sum(1 for r in gt_rows if r[1] == c)
        aps = []
        for tau in thresholds:
            scores, tps = [], []
            owner = {}
            for f in range(n_frames):
                gts = [r for r in gt_rows if r[0] == f and r[1] == c]
                preds = [r for r in pred_rows if r[0] == f and r[1] == c]
                if cmap:
                    if not gts or not preds:
                        continue
                    gt_pts = [ref_interp(ref_interp(ref_eval_gt(r[2]), 20), 200) for r in gts]
                else:
                    gt_pts = [ref_interp(ref_eval_gt(r[2]), 200) for r in gts]
                pred_pts = [ref_interp(r[3], 200) for r in preds]
                tp, nearest = ref_frame_match(pred_pts, [r[2] for r in preds], gt_pts, tau)
                if cmap:
                    match_of_track = {}
                    for i, r in enumerate(preds):  # as MapTracker: keyed by prediction track id
                        match_of_track[r[4]] = gts[nearest[i]][3] if nearest[i] >= 0 else -1
                    for i, r in enumerate(preds):
                        key = match_of_track[r[4]]
                        if key not in owner:
                            owner[key] = r[4]
                        elif owner[key] != r[4]:
                            tp[i] = 0
                scores += [r[2] for r in preds]
                tps += list(tp)
            aps.append(ref_ap(scores, tps, n_gt) if n_gt else None)
        out[c] = aps
    return out


def random_scene(rng, n_frames=6):  # noqa: ANN001, ANN201
    gt_rows, pred_rows = [], []
    for f in range(n_frames):
        for c in range(3):
            for g in range(int(rng.integers(0, 4))):
                start = rng.uniform(-20, 20, 2)
                pts = start + np.cumsum(rng.normal(0, 2.0, (int(rng.integers(2, 7)), 2)), axis=0)
                track = int(rng.integers(0, 4))
                gt_rows.append((f, c, pts, track))
                for _ in range(int(rng.integers(0, 3))):
                    noisy = pts + rng.uniform(-1.2, 1.2, 2) + rng.normal(0, 0.1, pts.shape)
                    pred_rows.append((f, c, float(np.float32(round(rng.uniform(0, 1), 1))), noisy,
                                      int(rng.integers(0, 5))))
            for _ in range(int(rng.integers(0, 3))):
                pts = rng.uniform(-25, 25, 2) + np.cumsum(rng.normal(0, 3.0, (3, 2)), axis=0)
                pred_rows.append((f, c, float(np.float32(round(rng.uniform(0, 1), 1))), pts, int(rng.integers(0, 5))))
    pred_rows.sort(key=lambda r: r[0])
    return gt_rows, pred_rows


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_literal_reimplementation(tables, seed):
    rng = np.random.default_rng(seed)
    gt_rows, pred_rows = random_scene(rng)
    frames = tables.frames(6)
    result = evaluate_scene(frames, tables.gt(gt_rows), tables.pred(pred_rows), None, VECTOR)
    for name, cmap in (("map", False), ("cmap", True)):
        expected = ref_scene(gt_rows, pred_rows, 6, (0.5, 1.0, 1.5), cmap)
        for c in range(3):
            got = result.records[name].classes[c].ap_per_threshold()
            assert got == pytest.approx(expected[c], abs=1e-9), (name, c)
