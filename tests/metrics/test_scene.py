"""Scene artifact round trip, pooling = evaluating the concatenation, bad input, report columns."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from data_specs import scene_report
from data_specs.common import ContractError
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.metrics import (
    MetricsConfig, evaluate_scene, pool, read_scene_metrics, scene_report_metrics, write_scene_metrics,
)
from histrackmap.metrics.config import MetricsError
from histrackmap.types import Roi


def random_scene(tables, rng, scene_id, n_frames, offset_m):  # noqa: ANN001, ANN201
    """Random local elements over `n_frames` identity-rotation frames shifted by `offset_m` in x,
    predictions near GT (tracked) plus clutter, and a global map of noisy world lines."""
    poses = [se2_matrix(0.0, offset_m + 3.0 * f, 0.0) for f in range(n_frames)]
    world = [(1, LineString([(offset_m - 30 + 10 * k, -5 + 3 * k), (offset_m + 40 + 10 * k, -5 + 3 * k)]))
             for k in range(3)] + [(2, LineString([(offset_m - 30, 12), (offset_m + 60, 12)]))]
    gt_rows, pred_rows = [], []
    for f in range(n_frames):
        for track, (c, geom) in enumerate(world):
            local = shapely.get_coordinates(geom) - [offset_m + 3.0 * f, 0.0]
            clipped = shapely.clip_by_rect(LineString(local), -30, -15, 30, 15)
            if clipped.is_empty:
                continue
            pts = shapely.get_coordinates(clipped)
            gt_rows.append((f, c, pts, track))
            for copy in range(int(rng.integers(0, 3))):
                pred_rows.append((f, c, float(np.float32(round(rng.uniform(0.1, 1), 1))),
                                  pts + rng.normal(0, 0.6, 2), track * 10 + copy))
        gt_rows.append((f, 0, [(5, 5), (8, 5), (8, 8), (5, 8), (5, 5)], 99))
        pred_rows.append((f, 0, 0.7, [(5.2, 5), (8, 5), (8, 8.1), (5, 8), (5.2, 5)], 7))
        pred_rows.append((f, 1, float(np.float32(rng.uniform(0, 1))), rng.uniform(-20, 20, (3, 2)), 500 + f))
    global_rows = [(i, c, float(rng.uniform(0.2, 1)),
                    shapely.affinity.translate(g, 0, float(rng.normal(0, 0.4)))) for i, (c, g) in enumerate(world)]
    global_rows.append((len(world), 0, 0.7, Polygon([(offset_m + 5, 5), (offset_m + 8, 5), (offset_m + 8, 8),
                                                     (offset_m + 5, 8)])))
    return poses, gt_rows, pred_rows, global_rows


def build(tables, scene_id, parts):  # noqa: ANN001, ANN201
    poses, gt_rows, pred_rows, global_rows = parts
    return (tables.frames(len(poses), scene_id, poses=poses), tables.gt(gt_rows, scene_id),
            tables.pred(pred_rows, scene_id), tables.global_map(global_rows, scene_id))


def test_pooling_equals_concatenation(tables, tmp_path):
    rng = np.random.default_rng(4)
    a = random_scene(tables, rng, "a", 6, 0.0)
    b = random_scene(tables, rng, "b", 5, 5000.0)  # far away: no interaction in the global frame
    config = MetricsConfig()
    stored = []
    for name, parts in (("a", a), ("b", b)):
        write_scene_metrics(evaluate_scene(*build(tables, name, parts), config), tmp_path / name)
        stored.append(read_scene_metrics(tmp_path / name))
    pooled = pool(stored)
    # a U b as one scene: b's frames after a's, its track ids shifted so they stay distinct
    shift = len(a[0])
    union = (a[0] + b[0],
             a[1] + [(f + shift, c, p, t + 1000) for f, c, p, t in b[1]],
             a[2] + [(f + shift, c, s, p, t + 1000) for f, c, s, p, t in b[2]],
             a[3] + [(i + 100, c, s, g) for i, c, s, g in b[3]])
    together = evaluate_scene(*build(tables, "ab", union), config)
    for name in ("map", "cmap", "gmap"):
        for c in range(3):
            expected = together.records[name].classes[c].ap_per_threshold()
            got = pooled.metrics[name].classes[c].ap_per_threshold()
            assert got == pytest.approx(expected, abs=1e-12), (name, c)
        assert pooled.mean(name) == pytest.approx(together.records[name].mean_ap(), abs=1e-12)
    # pooled is not the mean of the two scenes' APs here
    per_scene = [m.records["map"].mean_ap() for m in stored]
    assert abs(pooled.mean("map") - np.mean(per_scene)) > 1e-6
    assert set(pooled.to_dict(per_scene=True)["scenes"]) == {"a", "b"}


def test_artifact_round_trip(tables, tmp_path):
    rng = np.random.default_rng(1)
    metrics = evaluate_scene(*build(tables, "a", random_scene(tables, rng, "a", 4, 0.0)), MetricsConfig())
    folder = write_scene_metrics(metrics, tmp_path / "scene")
    write_scene_metrics(metrics, folder)  # overwriting an artifact swaps it whole
    back = read_scene_metrics(folder)
    assert sorted(p.name for p in folder.iterdir()) == ["metrics.json", "records.parquet"]
    assert back.summary() == metrics.summary() and back.counts == metrics.counts
    assert back.config == metrics.config
    for name in metrics.records:
        for c in range(3):
            ours, theirs = metrics.records[name].classes[c], back.records[name].classes[c]
            np.testing.assert_array_equal(ours.tp, theirs.tp)
            np.testing.assert_array_equal(ours.score, theirs.score)
            np.testing.assert_array_equal(ours.source_index, theirs.source_index)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary leftovers


def test_scene_report_columns(tables):
    rng = np.random.default_rng(2)
    row = scene_report_metrics(evaluate_scene(*build(tables, "a", random_scene(tables, rng, "a", 3, 0.0)),
                                              MetricsConfig()))
    expected = set(scene_report.METRIC_COLUMNS) | set(scene_report.COUNT_COLUMNS)
    assert set(row) == expected
    assert row["n_gt_div"] == 3 and row["n_gt_bou"] == 1 and row["n_pred_ped"] == 1
    assert row["mAP"] == pytest.approx(np.mean([row["AP_ped"], row["AP_div"], row["AP_bou"]]))


def one_frame(tables, **overrides):  # noqa: ANN001, ANN201
    frames = tables.frames(1)
    gt = tables.gt([(0, 1, [(0, 0), (10, 0)], 0)])
    pred = tables.pred([(0, 1, 0.9, [(0, 0), (10, 0)], 0)])
    return {"frames": frames, "gt_instances": gt, "predictions": pred, **overrides}


@pytest.mark.parametrize("case, error, message", [
    ("scene", MetricsError, "does not match"),
    ("nan", ContractError, "non-finite"),
    ("one_point", ContractError, "fewer than 2 points"),
    ("class", ContractError, "unknown class id"),
    ("frame", MetricsError, "not in the frames table"),
])
def test_bad_input_is_a_clear_error(tables, case, error, message):
    pred = {
        "scene": tables.pred([(0, 1, 0.9, [(0, 0), (10, 0)], 0)], scene_id="other"),
        "nan": tables.pred([(0, 1, 0.9, [(0, 0), (np.nan, 0)], 0)]),
        "one_point": tables.pred([(0, 1, 0.9, [(0, 0)], 0)]),
        "class": tables.pred([(0, 3, 0.9, [(0, 0), (10, 0)], 0)]),
        "frame": tables.pred([(4, 1, 0.9, [(0, 0), (10, 0)], 0)]),
    }[case]
    inputs = one_frame(tables, predictions=pred)
    with pytest.raises(error, match=message):
        evaluate_scene(inputs["frames"], inputs["gt_instances"], inputs["predictions"], None,
                       MetricsConfig(metrics=("map", "cmap")))


def test_roi_without_thresholds():
    with pytest.raises(MetricsError, match="no chamfer threshold table for ROI 80x40"):
        MetricsConfig(roi=Roi(80, 40))
    assert MetricsConfig(roi=Roi(80, 40), chamfer_thresholds_m=(1.0, 2.0)).chamfer_thresholds_m == (1.0, 2.0)


def test_pool_rejects_mixed_thresholds(tables):
    inputs = one_frame(tables)
    a = evaluate_scene(*inputs.values(), None, MetricsConfig(metrics=("map",)))
    b_inputs = one_frame(tables, frames=tables.frames(1, "b"), gt_instances=tables.gt([], "b"),
                         predictions=tables.pred([], "b"))
    b = evaluate_scene(*b_inputs.values(), None, MetricsConfig(metrics=("map",), roi=Roi(100, 50)))
    with pytest.raises(MetricsError, match="different thresholds"):
        pool([a, b])
