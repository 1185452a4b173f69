"""GT / prediction track ids: MapTracker reference, raster conventions, matching rules by hand."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from scipy.optimize import linear_sum_assignment
from shapely.geometry import LineString

from data_specs import frames as frames_spec
from data_specs import gt_instances as gt_spec
from data_specs import predictions as pred_spec
from data_specs.common import points_to_arrow, points_to_list, poses_to_arrow
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.metrics import track_ids
from histrackmap.metrics.track_ids import assign_gt_track_ids, assign_prediction_track_ids
from histrackmap.types import ROI_60X30, MapClass

DIV, PED, BOU = int(MapClass.DIVIDER), int(MapClass.PED_CROSSING), int(MapClass.BOUNDARY)


def frames_table(poses: list[np.ndarray], scene: str = "s") -> pa.Table:
    n = len(poses)
    return pa.table({
        "dataset": ["av2"] * n, "scene_id": [scene] * n, "frame_index": pa.array(np.arange(n), pa.int32()),
        "timestamp_ns": pa.array(np.arange(n, dtype=np.int64) * 10**8 + 10**15), "sample_token": [""] * n,
        "location": [""] * n, "local2global": poses_to_arrow(np.stack(poses)),
        "ego2global": poses_to_arrow(np.stack(poses)),
        "cameras": pa.array([[] for _ in range(n)], pa.list_(frames_spec.CAMERA_TYPE)),
    }, schema=frames_spec.SCHEMA)


def gt_table(rows: list[tuple[int, int, list]], scene: str = "s") -> pa.Table:
    return pa.table({
        "dataset": ["av2"] * len(rows), "scene_id": [scene] * len(rows),
        "frame_index": pa.array([r[0] for r in rows], pa.int32()), "class_id": pa.array([r[1] for r in rows], pa.int8()),
        "points": points_to_arrow([np.asarray(r[2], dtype=np.float64) for r in rows]),
        "gt_track_id": pa.nulls(len(rows), pa.int64()),
    }, schema=gt_spec.SCHEMA)


def pred_table(rows: list[tuple], scene: str = "s") -> pa.Table:
    """rows: (frame, class, score, points[, track_id])."""
    return pa.table({
        "dataset": ["av2"] * len(rows), "scene_id": [scene] * len(rows),
        "frame_index": pa.array([r[0] for r in rows], pa.int32()), "class_id": pa.array([r[1] for r in rows], pa.int8()),
        "score": pa.array([r[2] for r in rows], pa.float32()),
        "track_id": pa.array([r[4] if len(r) > 4 else None for r in rows], pa.int64()),
        "points": points_to_arrow([np.asarray(r[3], dtype=np.float64) for r in rows]),
    }, schema=pred_spec.SCHEMA)


def ids_of(table: pa.Table, column: str = "gt_track_id") -> list:
    return table.column(column).to_pylist()


def forward(x_m: float) -> np.ndarray:
    return se2_matrix(0.0, x_m, 0.0)


# ---- MapTracker reference --------------------------------------------------------------------------
def test_gt_track_ids_reproduce_the_reference_up_to_renumbering(av2_dataroot, av2_reference):
    from histrackmap.datasets import api

    scene = api.list_scenes("av2", av2_dataroot, "val")[0]
    extracted = api.extract_scene("av2", av2_dataroot, scene, "val")
    gt = assign_gt_track_ids(extracted.frames, extracted.gt_instances, ROI_60X30)
    gt_spec.validate(gt)
    frame = gt.column("frame_index").to_numpy()
    cls = gt.column("class_id").to_numpy()
    ours = gt.column("gt_track_id").to_numpy()
    points = points_to_list(gt.column("points"))
    pairs = set()
    for k, ref_frame in enumerate(av2_reference["frames"]):
        for c in (0, 1, 2):
            theirs = [g for g in ref_frame["gt"] if g["label"] == c]
            mine = np.flatnonzero((frame == k) & (cls == c))
            cost = np.full((len(mine), len(theirs)), 1e9)
            for i, row in enumerate(mine):
                simple = np.asarray(LineString(points[row]).simplify(0.2, preserve_topology=True).coords)
                for j, g in enumerate(theirs):
                    if simple.shape == np.shape(g["points"]):
                        cost[i, j] = np.abs(simple - np.asarray(g["points"])).max()
            rows, cols = linear_sum_assignment(cost)
            assert len(rows) == len(theirs) and cost[rows, cols].max(initial=0) < 1e-6
            pairs |= {(c, int(ours[mine[i]]), theirs[j]["track_id"]) for i, j in zip(rows, cols)}
    # a bijection between our ids and theirs, class by class
    assert len({(c, o) for c, o, _ in pairs}) == len(pairs) == len({(c, t) for c, _, t in pairs})
    assert len(np.unique(ours)) == len(pairs)  # our ids are unique across classes too
    # the reference's matching vectors are MapTracker's 20-point resampling of the extracted geometry
    vectors = track_ids.normalised_vectors([points[r] for r in np.flatnonzero(frame == 0)], ROI_60X30,
                                           eps=track_ids.GT_NORMALISE_EPS)
    denormed = vectors * [60.0, 30.0] + [-30.0, -15.0]
    theirs20 = [np.asarray(g["points20"]) for g in av2_reference["frames"][0]["gt"]]
    assert max(min(np.abs(d - t).max() for t in theirs20 if t.shape == d.shape) for d in denormed) < 1e-9


# ---- raster conventions -----------------------------------------------------------------------------
def test_line_mask_uses_cv2_thickness_3_on_truncated_pixels_and_small_masks_are_dilated():
    import cv2

    line = np.array([[[20.0, 50.0], [120.0, 50.0]]])  # canvas pixels
    (mask,) = track_ids.rasterise(line, np.array([DIV]))
    assert mask.shape == (100, 200)
    # OpenCV's thickness-3 line is 5 rows across a horizontal run (radius 1.5 disc swept)
    assert mask[:, 70].tolist() == [0] * 48 + [1] * 5 + [0] * 47
    assert mask.sum() >= 20  # large enough: not dilated
    # canvas coordinates are truncated (MapTracker's np.int32), not rounded
    (same,) = track_ids.rasterise(line + 0.9, np.array([DIV]))
    np.testing.assert_array_equal(same, mask)

    (dot,) = track_ids.rasterise(np.array([[[50.0, 50.0], [50.0, 50.0]]]), np.array([DIV]))
    undilated = np.zeros((100, 200), np.uint8)
    cv2.polylines(undilated, [np.array([[50, 50], [50, 50]], np.int32)], False, 1, thickness=3)
    assert undilated.sum() < 20
    # dilation by the 7x7 ellipse, worked out as a union of shifted kernels
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    expected = np.zeros((100, 200), np.uint8)
    for y, x in np.argwhere(undilated):
        expected[y - 3:y + 4, x - 3:x + 4] |= kernel
    np.testing.assert_array_equal(dot, expected)


def test_ped_crossing_mask_is_filled():
    square = np.array([[[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0], [10.0, 10.0]]])
    (mask,) = track_ids.rasterise(square, np.array([PED]))
    assert mask.sum() == 21 * 21  # outline included
    assert mask[20, 20] == 1 and mask[9, 20] == 0


def test_mask_iou_matrix_by_hand():
    a = np.zeros((2, 100, 200), np.uint8)
    b = np.zeros((1, 100, 200), np.uint8)
    a[0, :10, :10] = 1  # 100 px
    a[1, 50:, :] = 1
    b[0, 5:10, :10] = 1  # 50 px inside a[0]
    np.testing.assert_allclose(track_ids.mask_iou(a, b), [[0.5], [0.0]])
    assert track_ids.mask_iou(a[:0], b).shape == (0, 1)


def test_moved_pixels_follow_the_pose_and_clamp_to_the_roi():
    vectors = track_ids.normalised_vectors([np.array([[0.0, 0.0], [10.0, 0.0]])], ROI_60X30, eps=0.0)
    same = track_ids.moved_pixels(vectors, ROI_60X30, np.eye(4))
    np.testing.assert_allclose(same, track_ids.current_pixels(vectors, ROI_60X30), atol=1e-4)
    # the ego moved 25 m forward: points at x = 0..10 are now at x = -25..-15; x < -30 clamps to 0 px
    moved = track_ids.moved_pixels(vectors, ROI_60X30, np.linalg.inv(forward(25.0)))
    assert moved[0, 0].tolist() == pytest.approx([(30 - 25) / 60 * 200, 50.0])
    far = track_ids.moved_pixels(vectors, ROI_60X30, np.linalg.inv(forward(50.0)))
    assert far[0, :, 0].max() == 0.0


# ---- GT matching rules ------------------------------------------------------------------------------
def test_static_divider_keeps_its_id_while_the_ego_drives_past():
    poses = [forward(2.0 * k) for k in range(4)]
    # a divider fixed in the world at y = 3, x in [0, 20]; in each ego frame it shifts back
    rows = [(k, DIV, [[-2.0 * k, 3.0], [20 - 2.0 * k, 3.0]]) for k in range(4)]
    rows += [(k, BOU, [[-2.0 * k, -8.0], [25 - 2.0 * k, -8.0]]) for k in range(4)]
    gt = assign_gt_track_ids(frames_table(poses), gt_table(rows), ROI_60X30)
    ids = ids_of(gt)
    assert len(set(ids[:4])) == 1 and len(set(ids[4:])) == 1 and ids[0] != ids[4]


def test_a_lost_track_never_returns_and_new_instances_get_new_ids():
    poses = [np.eye(4)] * 4
    a = [[-10.0, 3.0], [10.0, 3.0]]
    b = [[-10.0, -6.0], [10.0, -6.0]]
    rows = [(0, DIV, a), (1, DIV, a), (1, DIV, b), (3, DIV, a)]  # frame 2 empty: a is lost there
    ids = ids_of(assign_gt_track_ids(frames_table(poses), gt_table(rows), ROI_60X30))
    assert ids[0] == ids[1]
    assert len({ids[0], ids[2], ids[3]}) == 3
    assert ids == [0, 0, 1, 2]  # numbered by first appearance


def test_matching_is_per_class_and_needs_overlap():
    poses = [np.eye(4)] * 2
    line = [[-10.0, 0.0], [10.0, 0.0]]
    rows = [(0, DIV, line), (1, BOU, line), (1, DIV, [[-10.0, 10.0], [10.0, 10.0]])]
    ids = ids_of(assign_gt_track_ids(frames_table(poses), gt_table(rows), ROI_60X30))
    assert len(set(ids)) == 3  # same place but another class; same class but no overlap


def test_hungarian_gives_each_track_to_its_best_overlap():
    poses = [np.eye(4)] * 2
    a0, b0 = [[-20.0, 0.0], [20.0, 0.0]], [[-20.0, 1.2], [20.0, 1.2]]
    # next frame: b first in row order, both shifted a little towards each other
    rows = [(0, DIV, a0), (0, DIV, b0), (1, DIV, [[-20.0, 1.0], [20.0, 1.0]]), (1, DIV, [[-20.0, 0.15], [20.0, 0.15]])]
    ids = ids_of(assign_gt_track_ids(frames_table(poses), gt_table(rows), ROI_60X30))
    assert ids[2] == ids[1] and ids[3] == ids[0]


def test_unknown_frame_is_an_error():
    with pytest.raises(ValueError, match="frame_index 5"):
        assign_gt_track_ids(frames_table([np.eye(4)]), gt_table([(5, DIV, [[0.0, 0.0], [1.0, 0.0]])]), ROI_60X30)


# ---- predictions ---------------------------------------------------------------------------------
def test_predictions_match_against_the_last_five_frames_nearest_first():
    poses = [np.eye(4)] * 8
    line = [[-10.0, 3.0], [10.0, 3.0]]
    # seen in frame 0, missing in 1..4, back in 5 (4 frames apart: within the 5-frame history);
    # missing in 6, back in 7: matched to frame 5
    rows = [(0, DIV, 0.9, line), (5, DIV, 0.8, line), (7, DIV, 0.7, line)]
    ids = ids_of(assign_prediction_track_ids(frames_table(poses), pred_table(rows), ROI_60X30), "track_id")
    assert ids == [0, 0, 0]
    # six frames apart: beyond the history, a new track
    rows = [(0, DIV, 0.9, line), (6, DIV, 0.8, line)]
    ids = ids_of(assign_prediction_track_ids(frames_table(poses), pred_table(rows), ROI_60X30), "track_id")
    assert ids == [0, 1]


def test_predictions_threshold_given_ids_and_first_come_first_served():
    poses = [np.eye(4)] * 3
    line = [[-10.0, 3.0], [10.0, 3.0]]
    near = [[-10.0, 3.3], [10.0, 3.3]]
    rows = [
        (0, DIV, 0.9, line),
        (0, DIV, 0.3, [[-10.0, -5.0], [10.0, -5.0]]),  # too low a score: stays null, takes part in nothing
        (1, DIV, 0.8, near), (1, DIV, 0.7, line),  # both overlap track 0: Hungarian gives it to one
        (2, PED, 0.9, [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]], 41),  # a given id
    ]
    out = assign_prediction_track_ids(frames_table(poses), pred_table(rows), ROI_60X30)
    ids = ids_of(out, "track_id")
    assert ids[1] is None
    assert ids[4] == 41
    # new ids start above the given 41; in frame 1 one row inherits frame 0's track, the other is new
    assert ids[0] == 42
    assert (ids[3], ids[2]) == (42, 43)  # the identical line has the higher IoU
    pred_spec.validate(out)
    # all ids given: returned unchanged
    given = pred_table([(0, DIV, 0.9, line, 3)])
    assert assign_prediction_track_ids(frames_table(poses[:1]), given, ROI_60X30) is given


def test_prediction_ids_follow_the_ego_motion():
    poses = [forward(3.0 * k) for k in range(3)]
    rows = [(k, BOU, 0.9, [[-3.0 * k, -6.0], [20 - 3.0 * k, -6.0]]) for k in range(3)]
    ids = ids_of(assign_prediction_track_ids(frames_table(poses), pred_table(rows), ROI_60X30), "track_id")
    assert len(set(ids)) == 1
