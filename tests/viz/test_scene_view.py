"""The report page's per-scene JSON: centimetre delta encoding, and what it says of each element."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import shapely

import data_specs.frames
import data_specs.global_gt
import data_specs.gmap_matches
from data_specs.common import poses_to_arrow
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.merge.geoparquet import with_geo_metadata
from histrackmap.viz.scene_view import decode_path, encode_path, scene_view


def test_paths_are_centimetre_deltas_from_the_origin():
    origin = np.array([100.0, 200.0])
    xy = np.array([[100.0, 200.0], [101.234, 199.5], [105.0, 210.006]])
    assert encode_path(xy, origin) == [0, 0, 123, -50, 377, 1051]
    np.testing.assert_allclose(decode_path(encode_path(xy, origin), origin), xy, atol=0.005)
    assert encode_path(np.zeros((0, 2)), origin) == []


def _tables():  # noqa: ANN202
    poses = np.stack([se2_matrix(0.0, x, 5.0) for x in (10.0, 20.0, 30.0)])
    frames = data_specs.frames.validate(pa.table({
        "dataset": ["av2"] * 3, "scene_id": ["log-1"] * 3, "frame_index": pa.array([0, 1, 2], pa.int32()),
        "timestamp_ns": pa.array([0, 1, 2], pa.int64()), "sample_token": [""] * 3, "location": ["PIT"] * 3,
        "local2global": poses_to_arrow(poses), "ego2global": poses_to_arrow(poses),
        "cameras": pa.array([[] for _ in range(3)], pa.list_(data_specs.frames.CAMERA_TYPE))}))
    geoms = [shapely.LineString([(0, 0), (40, 0)]), shapely.LineString([(0, 10), (40, 10)])]
    global_map = with_geo_metadata(pa.table({
        "dataset": ["av2"] * 2, "scene_id": ["log-1"] * 2, "instance_id": pa.array([3, 4], pa.int64()),
        "class_id": pa.array([1, 1], pa.int8()), "score": pa.array([0.91234, 0.5], pa.float32()),
        "n_frames": pa.array([3, 1], pa.int32()), "first_frame": pa.array([0, 2], pa.int32()),
        "last_frame": pa.array([2, 2], pa.int32()), "geometry": [shapely.to_wkb(g) for g in geoms]}), "f")
    gt_geoms = [shapely.MultiLineString([[(0, 0), (40, 0), (0, 0)]]), shapely.MultiLineString([[(0, 20), (40, 20)]])]
    global_gt = data_specs.global_gt.validate(pa.table({
        "dataset": ["av2"] * 2, "scene_id": ["log-1"] * 2, "gt_track_id": [7, 8], "class_id": pa.array([1, 1], pa.int8()),
        "n_frames": [3, 2], "first_frame": [0, 1], "last_frame": [2, 2], "area_px": [270, 270],
        "threshold": [0.75, 0.75], "matched_instance_id": pa.array([3, None], pa.int64()),
        "geometry": [shapely.to_wkb(g) for g in gt_geoms]}))
    matches = data_specs.gmap_matches.validate(pa.table({
        "dataset": ["av2"] * 2, "scene_id": ["log-1"] * 2, "instance_id": [3, 4], "class_id": pa.array([1, 1], pa.int8()),
        "score": pa.array([0.91234, 0.5], pa.float32()), "threshold": [0.75, 0.75],
        "status": ["matched", "false_positive"], "matched_gt_track_ids": [[7], []],
        "nearest_gt_m": [0.0, 10.0], "best_iou": pa.array([None, None], pa.float64())}))
    return global_map, frames, global_gt, matches


def test_scene_view_says_what_each_element_is_and_how_it_was_judged():
    view = scene_view(*_tables(), dataset="av2", scene_id="log-1")
    json.dumps(view, allow_nan=False)  # plain JSON
    assert view["origin"] == [0.0, 0.0] and view["size"] == [4000, 2000]  # x 0..40, y 0..20 m
    assert view["thr"] == {"line": 0.75, "ped": None}
    first, second = view["pred"]
    assert (first["i"], first["c"], first["s"], first["n"], first["f"], first["st"], first["g"]) == \
        (3, 1, 0.912, 3, [0, 2], "m", [7])
    assert first["p"] == [0, 0, 4000, 0] and "mk" not in first
    assert second["st"] == "f" and second["mk"] == [2000, 1000]  # its cross at the middle
    assert (first["d"], second["d"]) == (0.0, 10.0)  # nearest_gt_m
    gt_matched, gt_missed = view["gt"]
    assert gt_matched["m"] == 3 and "mk" not in gt_matched
    assert gt_missed["m"] is None and gt_missed["mk"] == [2000, 2000] and gt_missed["p"] == [[0, 2000, 4000, 0]]
    assert view["ego"] == [1000, 500, 1000, 0, 1000, 0]


def test_without_matching_the_view_has_predictions_only():
    global_map, frames, _, _ = _tables()
    view = scene_view(global_map, frames, None, None, dataset="av2", scene_id="log-1")
    assert view["gt"] == [] and [p["st"] for p in view["pred"]] == ["", ""] and view["thr"] == {"line": None, "ped": None}
