"""G-mAP: the worked examples of docs/metrics.md, and its parts checked by hand or independently."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon

from histrackmap.geometry.se3 import se2_matrix
from histrackmap.metrics import MetricsConfig, evaluate_scene
from histrackmap.metrics.config import MetricsError
from histrackmap.metrics.gmap import directed_cost, global_instance_match, polygon_match
from histrackmap.metrics.raster_global import draw_mask, farthest_point_sampling, mask_iou

GMAP = MetricsConfig(metrics=("gmap",))


def line(x0, y0, x1, y1, n=2):  # noqa: ANN001, ANN201
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=1)


def divider_ap(tables, gt_rows, predictions):  # noqa: ANN001, ANN201
    """One frame at the global origin; gt_rows (points, track); predictions (score, LineString)."""
    frames = tables.frames(1)
    gt = tables.gt([(0, 1, pts, track) for pts, track in gt_rows])
    gmap = tables.global_map([(i, 1, score, geom) for i, (score, geom) in enumerate(predictions)])
    return evaluate_scene(frames, gt, tables.pred([]), gmap, GMAP).records["gmap"].classes[1]


def test_example_1_one_prediction_covers_two_gts(tables):
    div = divider_ap(tables, [(line(0, 0, 10, 0), 0), (line(10, 0, 20, 0), 1)],
                     [(0.9, LineString([(0, 0), (20, 0)]))])
    np.testing.assert_array_equal(div.tp, [[2, 2, 2, 2]])
    assert div.ap_per_threshold() == [1.0] * 4 and div.ap() == 1.0


def test_example_2_incomplete_prediction(tables):
    div = divider_ap(tables, [(line(0, 0, 10, 0), 0), (line(10, 0, 20, 0), 1)],
                     [(0.9, LineString([(0, 0), (10, 0)]))])
    np.testing.assert_array_equal(div.tp, [[1, 1, 1, 1]])
    np.testing.assert_array_equal(div.fp, [[0, 0, 0, 0]])
    assert div.ap() == pytest.approx(0.5)


def test_example_3_valid_fp_then_nothing_new(tables):
    div = divider_ap(tables, [(line(0, 0, 10, 0), 0)],
                     [(0.9, LineString([(0, 0.6), (10, 0.6)])), (0.5, LineString([(0, 0), (10, 0)]))])
    assert div.ap_per_threshold() == pytest.approx([0.5, 0.5, 1.0, 1.0])
    assert div.ap() == pytest.approx(0.75)
    # at tau 0.75 / 1.0 P2 covers nothing new: TP = FP = 0 there, so it is kept only for tau <= 0.5
    np.testing.assert_array_equal(div.tp, [[0, 0, 1, 1], [1, 1, 0, 0]])
    np.testing.assert_array_equal(div.fp, [[1, 1, 0, 0], [0, 0, 0, 0]])


def test_far_prediction_is_ignored_not_fp(tables):
    """A prediction farther than tau + tau_valid from every GT lies in unlabelled area: dropped."""
    div = divider_ap(tables, [(line(0, 0, 10, 0), 0)],
                     [(0.9, LineString([(0, 4), (10, 4)])), (0.5, LineString([(0, 0), (10, 0)]))])
    assert len(div) == 1 and div.ap() == 1.0


def test_example_4_gt_through_merge_scores_above_099(tables):
    """GT of a moving ego (5 frames, 6 m apart, a turn) fed back as predictions with the GT track
    ids, merged by the merge stage: G-mAP >= 0.99."""
    merge = pytest.importorskip("histrackmap.merge")
    world = {  # global geometry of each element
        (1, 0): LineString([(-40, 1.8), (60, 1.8)]), (1, 1): LineString([(-40, -1.8), (60, -1.8)]),
        (2, 0): LineString([(-40, 6), (60, 6)]), (2, 1): LineString([(-40, -6), (60, -6)]),
        (0, 0): Polygon([(20, -6), (24, -6), (24, 6), (20, 6)]),
    }
    poses = [se2_matrix(0.02 * i, 6.0 * i, 0.2 * i) for i in range(5)]
    roi = shapely.box(-30, -15, 30, 15)
    gt_rows = []
    for f, pose in enumerate(poses):
        inverse = np.linalg.inv(pose)
        for (c, track), geom in world.items():
            coords = shapely.get_coordinates(geom.exterior if c == 0 else geom)
            local = coords @ inverse[:2, :2].T + inverse[:2, 3]
            clipped = shapely.intersection(Polygon(local) if c == 0 else LineString(local), roi)
            if clipped.is_empty:
                continue
            pts = shapely.get_coordinates(clipped.exterior if c == 0 else clipped)
            gt_rows.append((f, c, pts, track))
    frames = tables.frames(5, poses=poses)
    gt = tables.gt(gt_rows)
    pred = tables.pred([(f, c, 1.0, pts, track) for f, c, pts, track in gt_rows])
    gmap = merge.merge_scene(frames, pred, merge.MergeConfig())
    result = evaluate_scene(frames, gt, pred, gmap, GMAP)
    assert result.records["gmap"].mean_ap() >= 0.99
    assert result.counts["n_gt_div"] == 2 and result.counts["n_gt_bou"] == 2
    assert result.counts["n_gt_ped"] == 1


def test_segments_of_n_frames(tables):
    """GT divider seen in frames 0-3, the prediction track only in frames 0-1. Whole scene: one GT,
    covered -> 1. Segments of 2 frames: the second segment has the GT again and no prediction ->
    N_gt 2, one TP -> 0.5."""
    pytest.importorskip("histrackmap.merge")
    frames = tables.frames(4)
    gt = tables.gt([(f, 1, line(0, 0, 10, 0), 0) for f in range(4)])
    pred = tables.pred([(f, 1, 0.8, line(0, 0.05, 10, 0.05), 5) for f in range(2)])
    whole = tables.global_map([(0, 1, 0.8, LineString([(0, 0.05), (10, 0.05)]))])
    assert evaluate_scene(frames, gt, pred, whole, GMAP).records["gmap"].classes[1].ap() == 1.0
    segmented = evaluate_scene(frames, gt, pred, None, MetricsConfig(metrics=("gmap",), gmap_segment_frames=2))
    div = segmented.records["gmap"].classes[1]
    assert div.n_gt == 2 and div.ap() == pytest.approx(0.5)
    assert segmented.counts["n_gt_div"] == 2 and segmented.counts["n_pred_div"] == 1


def test_ped_crossing_iou_thresholds(tables):
    """GT square 4 x 4 m; predicted rectangle covering 3/4 of it (IoU 0.75) -> TP at every t up to
    0.75 (raster IoU within a pixel row of 0.75, so the check uses a 3.3 m wide prediction: IoU
    0.825); a second copy has no free GT left -> FP."""
    frames = tables.frames(1)
    square = [(0, 0), (4, 0), (4, 4), (0, 4), (0, 0)]
    gt = tables.gt([(0, 0, square, 5)])
    gmap = tables.global_map([(0, 0, 0.9, Polygon([(0, 0), (3.3, 0), (3.3, 4), (0, 4)])),
                              (1, 0, 0.8, Polygon([(0, 0), (3.3, 0), (3.3, 4), (0, 4)]))])
    ped = evaluate_scene(frames, gt, tables.pred([]), gmap, GMAP).records["gmap"].classes[0]
    np.testing.assert_array_equal(ped.tp, [[1] * 6, [0] * 6])
    assert ped.ap() == pytest.approx(1.0)


def test_empty_predicted_geometries(tables):
    """An empty predicted line is ignored (far from every GT); an empty polygon is an FP."""
    frames = tables.frames(1)
    gt = tables.gt([(0, 1, line(0, 0, 10, 0), 0), (0, 0, [(0, 0), (4, 0), (4, 4), (0, 4), (0, 0)], 1)])
    gmap = tables.global_map([(0, 1, 0.9, LineString()), (1, 1, 0.5, LineString([(0, 0), (10, 0)])),
                              (2, 0, 0.9, Polygon())])
    records = evaluate_scene(frames, gt, tables.pred([]), gmap, GMAP).records["gmap"]
    assert records.classes[1].ap() == 1.0 and len(records.classes[1]) == 1
    assert records.classes[0].ap() == 0.0 and records.classes[0].fp.tolist() == [[1.0] * 6]


def test_gmap_needs_a_global_map(tables):
    frames = tables.frames(1)
    with pytest.raises(MetricsError, match="global_map"):
        evaluate_scene(frames, tables.gt([]), tables.pred([]), None, GMAP)


# ---- parts --------------------------------------------------------------------------------------

def test_directed_cost_is_exact_point_to_segment():
    rng = np.random.default_rng(0)
    points = [rng.uniform(-5, 5, (50, 2)), rng.uniform(-5, 5, (7, 2))]
    lines = [np.cumsum(rng.normal(0, 2, (6, 2)), axis=0), np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])]
    cost = directed_cost(points, lines, cutoff=1e9)
    for i, v in enumerate(lines):
        geom = LineString(v) if i == 0 else LineString([(0, 0), (1, 1)])  # same line, no zero-length segment
        for j, q in enumerate(points):
            expected = np.mean([geom.distance(Point(p)) for p in q])
            assert cost[i, j] == pytest.approx(expected, abs=1e-12)
    capped = directed_cost(points, lines, cutoff=0.5)
    assert np.all(np.isinf(capped[cost > 0.5]))


def test_alg1_and_polygon_match_by_hand():
    cost = np.array([[0.1, 0.2, 9.0], [0.1, 9.0, 9.0], [2.4, 9.0, 9.0]])
    tp, fp = global_instance_match(cost, np.array([0.9, 0.8, 0.7]), tau=0.5, tau_valid=2.0)
    np.testing.assert_array_equal(tp, [2, 0, 0])  # P2's GT already covered: TP = FP = 0
    np.testing.assert_array_equal(fp, [0, 0, 1])  # P3: 2.4 <= 2.5 -> valid FP
    iou = np.array([[0.6, 0.8], [0.7, 0.1]])
    tp, fp = polygon_match(iou, np.array([0.9, 0.8]), threshold=0.6)
    np.testing.assert_array_equal(tp, [1, 1])  # P1 takes GT2 (0.8), P2 the free GT1 (0.7)
    tp, fp = polygon_match(iou, np.array([0.9, 0.8]), threshold=0.75)
    np.testing.assert_array_equal(tp, [1, 0])


def test_raster_and_fps():
    horizontal = draw_mask([line(0.01, 0.01, 2.99, 0.01)], 0.15, filled=False)
    centres = horizontal.pixel_centres()
    assert np.allclose(centres[:, 1], 0.075)  # one row: y in [0, 0.15)
    assert centres[:, 0].min() == pytest.approx(0.075) and centres[:, 0].max() == pytest.approx(2.925)
    square = draw_mask([np.array([(0, 0), (1.5, 0), (1.5, 1.5), (0, 1.5)])], 0.15, filled=True)
    assert square.area_px in (100, 110, 121)  # 10 x 10 cells, give or take the closing edge row / col
    assert mask_iou(square, square) == 1.0
    far = draw_mask([np.array([(10, 10), (11, 10), (11, 11)])], 0.15, filled=True)
    assert mask_iou(square, far) == 0.0
    grid = np.array([(x, y) for y in range(3) for x in range(4)], dtype=float)
    picked = farthest_point_sampling(grid, 3)
    np.testing.assert_array_equal(picked, [[0, 0], [3, 2], [2, 0]])  # start, farthest, then first of ties
    assert len(farthest_point_sampling(grid, 50)) == 12
