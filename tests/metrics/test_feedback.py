"""Ground truth fed back as predictions scores 1.0 on mAP and C-mAP and >= 0.99 on G-mAP (through
the merge stage): on the shared AV2 log (our extractor, and MapTracker's own extraction in the
reference JSON with its GT track ids) and on a generated nuScenes-format scene."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from data_specs import gt_instances as gt_spec
from data_specs.common import points_to_arrow, poses_to_arrow
from histrackmap.geometry.se3 import make_se3
from histrackmap.metrics import MetricsConfig, evaluate_scene


def as_predictions(gt: pa.Table, track_ids: pa.Array | None) -> pa.Table:
    ids = track_ids if track_ids is not None else pa.nulls(gt.num_rows, pa.int64())
    return pa.table({
        "dataset": gt["dataset"], "scene_id": gt["scene_id"], "frame_index": gt["frame_index"],
        "class_id": gt["class_id"], "score": pa.array(np.ones(gt.num_rows, dtype=np.float32)),
        "track_id": ids, "points": gt["points"],
    })


@pytest.fixture(scope="module")
def av2_scene(av2_dataroot):  # noqa: ANN001, ANN201
    api = pytest.importorskip("histrackmap.datasets.api")
    scene = api.list_scenes("av2", av2_dataroot, "val")[0]
    extracted = api.extract_scene("av2", av2_dataroot, scene, "val")
    return extracted.frames, extracted.gt_instances


@pytest.fixture(scope="module")
def nuscenes_scene(tmp_path_factory):  # noqa: ANN001, ANN201
    road_module = pytest.importorskip("histrackmap.synthetic.nuscenes_straight_road")
    writer = pytest.importorskip("histrackmap.synthetic.nuscenes_writer")
    api = pytest.importorskip("histrackmap.datasets.api")
    road = road_module.StraightRoad()
    scene = road.scene("scene-0103", start_s_m=150, lane_t_m=1.75, speed_mps=8, n_keyframes=16,
                       start_timestamp_us=1_533_000_000_000_000)
    root = writer.write_nuscenes_dataroot(tmp_path_factory.mktemp("nusc") / "nuscenes",
                                          road_module.straight_road_dataset(road, (scene,)))
    (info,) = api.list_scenes("nuscenes", root, "mini_val")
    extracted = api.extract_scene("nuscenes", root, info, "mini_val")
    return extracted.frames, extracted.gt_instances


def check_fed_back(frames: pa.Table, gt: pa.Table) -> None:
    merge = pytest.importorskip("histrackmap.merge")
    from histrackmap.metrics.track_ids import assign_gt_track_ids

    gt = assign_gt_track_ids(frames, gt, MetricsConfig().roi)
    pred = as_predictions(gt, gt["gt_track_id"])
    global_map = merge.merge_scene(frames, pred, merge.MergeConfig())
    result = evaluate_scene(frames, gt, pred, global_map, MetricsConfig())
    assert result.records["map"].mean_ap() == 1.0
    assert result.records["cmap"].mean_ap() == 1.0
    assert result.records["gmap"].mean_ap() >= 0.99
    for name in ("map", "cmap"):
        assert all(ap == 1.0 for c in result.records[name].classes for ap in c.ap_per_threshold())
    assert min(result.counts[f"n_gt_{c}"] for c in ("ped", "div", "bou")) > 0


def test_av2_gt_fed_back_scores_one(av2_scene):
    check_fed_back(*av2_scene)


def test_generated_nuscenes_gt_fed_back_scores_one(nuscenes_scene):
    check_fed_back(*nuscenes_scene)


def test_av2_gt_fed_back_with_derived_ids(av2_scene):
    """No track ids anywhere: GT ids and prediction ids are both derived (MapTracker's tools)."""
    frames, gt = av2_scene
    result = evaluate_scene(frames, gt, as_predictions(gt, None), None, MetricsConfig(metrics=("map", "cmap")))
    assert result.records["map"].mean_ap() == 1.0 and result.records["cmap"].mean_ap() == 1.0


def test_maptracker_reference_gt_fed_back(av2_reference):
    """MapTracker's own eval GT and GT track ids of the shared log, 40 frames, 481 instances."""
    rows = [(f, g) for f, frame in enumerate(av2_reference["frames"]) for g in frame["gt"]]
    n = len(av2_reference["frames"])
    scene = av2_reference["frames"][0]["scene"]
    poses = np.stack([make_se3(np.array(fr["ego2global_rotation"]), np.array(fr["ego2global_translation"]))
                      for fr in av2_reference["frames"]])
    from data_specs import frames as frames_spec

    frames = pa.table({
        "dataset": ["av2"] * n, "scene_id": [scene] * n, "frame_index": pa.array(np.arange(n), pa.int32()),
        "timestamp_ns": pa.array([fr["timestamp_ns"] for fr in av2_reference["frames"]], pa.int64()),
        "sample_token": [fr["token"] for fr in av2_reference["frames"]], "location": ["PIT"] * n,
        "local2global": poses_to_arrow(poses), "ego2global": poses_to_arrow(poses),
        "cameras": pa.array([[] for _ in range(n)], pa.list_(frames_spec.CAMERA_TYPE)),
    }, schema=frames_spec.SCHEMA)
    gt = pa.table({
        "dataset": ["av2"] * len(rows), "scene_id": [scene] * len(rows),
        "frame_index": pa.array([f for f, _ in rows], pa.int32()),
        "class_id": pa.array([g["label"] for _, g in rows], pa.int8()),
        "points": points_to_arrow([np.asarray(g["points"], dtype=np.float64) for _, g in rows]),
        "gt_track_id": pa.array([g["track_id"] for _, g in rows], pa.int64()),
    }, schema=gt_spec.SCHEMA)
    result = evaluate_scene(frames, gt, as_predictions(gt, gt["gt_track_id"]), None,
                            MetricsConfig(metrics=("map", "cmap")))
    for name in ("map", "cmap"):
        records = result.records[name]
        assert records.mean_ap() == 1.0
        assert sum(c.n_gt for c in records.classes) == 481
