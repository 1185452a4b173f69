"""G-mAP's matching as tables (global_gt, gmap_matches): who covered whom at the middle threshold,
worked out by hand on the docs/metrics.md examples."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from histrackmap.metrics import MetricsConfig, evaluate_scene
from histrackmap.metrics.gmap_tables import gmap_tables, middle_threshold_index
from histrackmap.metrics.raster_global import draw_mask, mask_outlines

GMAP = MetricsConfig(metrics=("gmap",))


def _line(x0, y0, x1, y1):  # noqa: ANN001, ANN202
    return np.array([[x0, y0], [x1, y1]], dtype=float)


def _tables(tables, gt_rows, predictions):  # noqa: ANN001, ANN202
    frames = tables.frames(1)
    gt = tables.gt([(0, c, pts, track) for c, pts, track in gt_rows])
    gmap = tables.global_map([(10 + i, c, score, geom) for i, (c, score, geom) in enumerate(predictions)])
    metrics = evaluate_scene(frames, gt, tables.pred([]), gmap, GMAP)
    return gmap_tables(metrics.gmap_match, metrics.dataset, metrics.scene_id)


def test_middle_threshold_is_the_upper_middle():
    assert GMAP.gmap_distance_thresholds_m[middle_threshold_index(GMAP.gmap_distance_thresholds_m)] == 0.75
    assert GMAP.gmap_iou_thresholds[middle_threshold_index(GMAP.gmap_iou_thresholds)] == pytest.approx(0.65)


def test_one_prediction_covering_two_gts_and_a_missed_one(tables):
    # GT A (0..10), B (10..20) covered by one long prediction; GT C (0..10 at y = 30) missed;
    # prediction at y = 31.5 is 1.5 m from C: > 0.75, <= 0.75 + 2: a false positive; one at y = 60 unscored
    global_gt, matches = _tables(tables, [(1, _line(0, 0, 10, 0), 0), (1, _line(10, 0, 20, 0), 1),
                                          (1, _line(0, 30, 10, 30), 2)],
                                 [(1, 0.9, LineString([(0, 0), (20, 0)])), (1, 0.8, LineString([(0, 31.5), (10, 31.5)])),
                                  (1, 0.7, LineString([(0, 60), (10, 60)])), (1, 0.6, LineString([(0, 0.1), (10, 0.1)]))])
    gt = {r["gt_track_id"]: r for r in global_gt.to_pylist()}
    assert gt[0]["matched_instance_id"] == 10 and gt[1]["matched_instance_id"] == 10
    assert gt[2]["matched_instance_id"] is None
    assert {r["threshold"] for r in global_gt.to_pylist()} == {0.75}
    rows = {r["instance_id"]: r for r in matches.to_pylist()}
    assert rows[10]["status"] == "matched" and rows[10]["matched_gt_track_ids"] == [0, 1]
    assert rows[11]["status"] == "false_positive" and rows[11]["matched_gt_track_ids"] == []
    assert rows[11]["nearest_gt_m"] == pytest.approx(1.5, abs=0.08)  # GT points are pixel centres (0.15 m)
    assert rows[12]["status"] == "unscored" and rows[12]["nearest_gt_m"] is None  # inf: nothing near
    assert rows[13]["status"] == "duplicate"  # within 0.75 m of A, which the better prediction covered
    assert [r["score"] for r in matches.to_pylist()] == pytest.approx([0.9, 0.8, 0.7, 0.6])


def test_crossings_take_one_gt_each(tables):
    square = Polygon([(0, 0), (4, 0), (4, 4), (0, 4)])
    global_gt, matches = _tables(tables, [(0, shapely.get_coordinates(square.exterior), 5)],
                                 [(0, 0.9, square), (0, 0.8, square)])
    rows = matches.to_pylist()
    assert [r["status"] for r in rows] == ["matched", "false_positive"]
    assert rows[0]["matched_gt_track_ids"] == [5] and rows[1]["matched_gt_track_ids"] == []
    assert rows[0]["best_iou"] > 0.9 and rows[0]["nearest_gt_m"] is None
    (gt,) = global_gt.to_pylist()
    assert gt["matched_instance_id"] == 10 and gt["threshold"] == pytest.approx(0.65)
    outline = shapely.from_wkb(gt["geometry"])
    assert outline.geom_type == "MultiPolygon"
    assert outline.area == pytest.approx(16.0, rel=0.1)  # through the border pixels' centres


def test_outline_of_a_line_mask_runs_along_it():
    mask = draw_mask([_line(0, 0, 10, 0)], 0.15, filled=False)
    (shape,) = mask_outlines(mask, filled=False)
    (ring,) = shape
    assert np.abs(ring[:, 1]).max() < 0.15 and ring[:, 0].min() < 0.15 and ring[:, 0].max() > 9.85
    assert len(ring) <= 6  # simplified to a pixel: the two ends (and the way back)


def test_outline_of_a_crossing_with_a_hole_and_a_speck():
    ring = np.array([[0, 0], [6, 0], [6, 6], [0, 6]], dtype=float)
    hole = np.array([[2, 2], [4, 2], [4, 4], [2, 4]], dtype=float)
    shapes = mask_outlines(draw_mask([ring], 0.15, filled=True, holes=[hole]), filled=True)
    (shape,) = shapes
    outline = shapely.Polygon(shape[0], shape[1:])
    assert len(shape) == 2 and outline.area == pytest.approx(36.0 - 4.0, rel=0.1)
    speck = mask_outlines(draw_mask([np.array([[1.0, 1.0], [1.01, 1.0], [1.01, 1.01]])], 0.15, filled=True), filled=True)
    assert len(speck) == 1 and len(speck[0][0]) <= 2  # one pixel: too small for a polygon, dropped by gmap_tables
