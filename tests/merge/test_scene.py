"""merge_scene on real frames / predictions tables: rigid invariance, hand-made scenes, bad input."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import shapely

from data_specs import global_map
from data_specs.common import ContractError
from histrackmap.geometry.se3 import se2_matrix, transform_points_2d
from histrackmap.merge import MergeConfig, merge_scene
from histrackmap.merge.geoparquet import frame_name_of, to_shapely


def _moved(geometry: shapely.Geometry, global2_SE3_global: np.ndarray) -> shapely.Geometry:
    return shapely.transform(geometry, lambda xy: transform_points_2d(global2_SE3_global, xy))


@pytest.mark.parametrize("simplify_m", [0.5, 0.0])
def test_rotating_and_translating_the_input_moves_the_merged_map_rigidly(scene_builders, simplify_m):
    b = scene_builders
    poses, rows, _ = b["curved_scene"](20)
    predictions = b["predictions"](rows)
    config = MergeConfig(simplify_m=simplify_m)
    reference = merge_scene(b["frames"](poses), predictions, config)
    assert reference.num_rows >= 7
    for G in (se2_matrix(np.pi / 2, 0.0, 0.0), se2_matrix(0.7, 4512.25, -2261.5), se2_matrix(-2.9, -80.0, 13.0)):
        moved_input = merge_scene(b["frames"](np.einsum("ij,njk->nik", G, poses)), predictions, config)
        for column in ("instance_id", "class_id", "score", "n_frames", "first_frame", "last_frame"):
            assert moved_input.column(column).equals(reference.column(column)), column
        for expected, actual in zip(to_shapely(reference), to_shapely(moved_input)):
            expected = _moved(expected, G)
            assert shapely.get_num_coordinates(actual) == shapely.get_num_coordinates(expected)
            assert shapely.hausdorff_distance(expected, actual) < 1e-6
            np.testing.assert_allclose(shapely.get_coordinates(actual), shapely.get_coordinates(expected), atol=1e-6)


def test_straight_divider_seen_in_ten_overlapping_frames_is_one_piece(scene_builders):
    # Ego moves 5 m per frame along x; each frame sees the divider y = 3 over x in [-30, 30]
    # (local), i.e. global x in [5f - 30, 5f + 30]: the union is x in [-30, 75].
    b = scene_builders
    poses = b["straight_drive"](10, 5.0)
    scores = 0.5 + 0.05 * np.arange(10)
    rows = [(f, 1, scores[f], 7, np.c_[np.linspace(-30, 30, 20), np.full(20, 3.0)]) for f in range(10)]
    table = merge_scene(b["frames"](poses), b["predictions"](rows))
    global_map.validate(table)
    assert table.num_rows == 1
    row = table.to_pylist()[0]
    assert (row["instance_id"], row["class_id"], row["n_frames"], row["first_frame"], row["last_frame"]) == (0, 1, 10, 0, 9)
    assert row["score"] == pytest.approx(0.725, abs=1e-6)  # mean of 0.50, 0.55, ..., 0.95
    line = to_shapely(table)[0]
    np.testing.assert_allclose(shapely.get_coordinates(line), [[-30, 3], [75, 3]], atol=1e-9)


def test_two_disjoint_observations_give_two_pieces_with_their_own_frames(scene_builders):
    b = scene_builders
    poses = b["straight_drive"](2, 40.0)  # second frame 40 m on: the two sightings do not overlap
    line = np.c_[np.linspace(-10, 10, 5), np.zeros(5)]
    table = merge_scene(b["frames"](poses), b["predictions"]([(0, 1, 0.9, 3, line), (1, 1, 0.5, 3, line)]))
    assert table.column("instance_id").to_pylist() == [0, 1]
    assert table.column("first_frame").to_pylist() == [0, 1]
    assert table.column("n_frames").to_pylist() == [1, 1]
    np.testing.assert_allclose(table.column("score").to_numpy(), 0.7, atol=1e-6)  # the track's mean
    lines = to_shapely(table)
    np.testing.assert_allclose(shapely.get_coordinates(lines[0]), [[-10, 0], [10, 0]])
    np.testing.assert_allclose(shapely.get_coordinates(lines[1]), [[30, 0], [50, 0]])


def test_each_class_gets_its_geometry_type_and_rows_are_ordered_by_class_then_track(scene_builders):
    b = scene_builders
    poses = b["straight_drive"](1, 0.0)
    square = np.array([[0, 0], [3, 0], [3, 3], [0, 3], [0, 0]], dtype=float)
    rows = [(0, 2, 0.9, 5, np.c_[np.linspace(0, 20, 3), np.full(3, 9.0)]),
            (0, 1, 0.8, 9, np.c_[np.linspace(0, 20, 3), np.full(3, 2.0)]),
            (0, 1, 0.7, 2, np.c_[np.linspace(0, 20, 3), np.full(3, -2.0)]),
            (0, 0, 0.6, 4, square)]
    table = merge_scene(b["frames"](poses), b["predictions"](rows))
    assert table.column("class_id").to_pylist() == [0, 1, 1, 2]
    np.testing.assert_allclose(table.column("score").to_numpy(), [0.6, 0.7, 0.8, 0.9], atol=1e-6)
    assert list(shapely.get_type_id(to_shapely(table))) == [3, 1, 1, 1]
    assert frame_name_of(table) == "av2 city frame (PIT)"


def test_ground_truth_tracks_of_the_curved_scene_merge_onto_their_elements(scene_builders):
    # Noise-free clipped observations (the GT case): each element gives one piece that lies on
    # the element and covers every point observed of it.
    b = scene_builders
    poses, rows, elements = b["curved_scene"](20, noise_m=0.0, resample=False)
    exact = MergeConfig(simplify_m=0.0, working_tolerance_m=0.0)
    for config, tolerance in ((exact, 1e-6), (MergeConfig(simplify_m=0.0), 0.1), (MergeConfig(), 0.55)):
        table = merge_scene(b["frames"](poses), b["predictions"](rows), config)
        tracks = [track for _, track in sorted({(r[1], r[3]) for r in rows})]  # the rows' order: class, track
        assert table.num_rows == len(tracks)  # one piece per element
        for geometry, track in zip(to_shapely(table), tracks):
            cls, polyline = elements[track]
            truth = shapely.Polygon(polyline) if cls == 0 else shapely.linestrings(polyline)
            samples = shapely.line_interpolate_point(geometry.boundary if cls == 0 else geometry,
                                                     np.linspace(0, 1, 400), normalized=True)
            assert shapely.distance(samples, truth.boundary if cls == 0 else truth).max() < tolerance
            seen = np.concatenate([transform_points_2d(poses[f], pts) for f, c, _, t, pts in rows if t == track])
            assert shapely.distance(shapely.points(seen), geometry).max() < tolerance


def test_empty_predictions_give_an_empty_valid_map(scene_builders):
    b = scene_builders
    table = merge_scene(b["frames"](b["straight_drive"](3, 1.0)), b["predictions"]([]))
    assert table.num_rows == 0
    global_map.validate(table)


def test_rows_without_a_track_id_are_not_merged(scene_builders):
    """A null track id marks an untracked detection: the map holds the tracked line alone."""
    b = scene_builders
    line = np.c_[np.linspace(0, 10, 3), np.zeros(3)]
    far = line + [0.0, 8.0]
    predictions = b["predictions"]([(0, 1, 0.9, 1, line), (0, 1, 0.95, None, far)])
    table = merge_scene(b["frames"](b["straight_drive"](1, 0.0)), predictions)
    assert table.num_rows == 1
    assert table.column("score").to_pylist() == pytest.approx([0.9])


def test_predictions_of_another_scene_or_an_unknown_frame_are_rejected(scene_builders):
    b = scene_builders
    line = np.c_[np.linspace(0, 10, 3), np.zeros(3)]
    frames = b["frames"](b["straight_drive"](2, 1.0))
    with pytest.raises(ContractError, match="not of the frames' scene"):
        merge_scene(frames, b["predictions"]([(0, 1, 0.9, 1, line)], scene_id="scene-b"))
    with pytest.raises(ContractError, match="frame 5 is not in the scene's frames"):
        merge_scene(frames, b["predictions"]([(0, 1, 0.9, 1, line), (5, 1, 0.9, 1, line)]))


def test_cross_track_dedup_is_off_by_default_and_drops_the_shorter_copy(scene_builders):
    b = scene_builders
    frames = b["frames"](b["straight_drive"](1, 0.0))
    rows = [(0, 1, 0.9, 1, np.c_[np.linspace(0, 20, 3), np.zeros(3)]),
            (0, 1, 0.8, 2, np.c_[np.linspace(5, 15, 3), np.full(3, 0.1)])]  # a shorter duplicate
    assert merge_scene(frames, b["predictions"](rows)).num_rows == 2
    deduped = merge_scene(frames, b["predictions"](rows), MergeConfig(dedup_across_tracks=True))
    assert deduped.num_rows == 1
    assert deduped.column("score").to_pylist() == [pytest.approx(0.9)]
    assert deduped.column("instance_id").to_pylist() == [0]


def test_merge_config_rejects_bad_values():
    with pytest.raises(ValueError, match="buffer_m"):
        MergeConfig(buffer_m=0.0)
    with pytest.raises(ValueError, match="boundary_skip_covered"):
        MergeConfig(boundary_skip_covered=1.5)
    assert MergeConfig().match_radius_m == 2.0


def test_ground_truth_of_the_shared_av2_log_merges_onto_its_tracks(av2_dataroot):
    # GT fed in as predictions, gt_track_id as track id: one piece per GT track, lying within
    # 0.1 m of the track's observations, and every observed point within 0.2 m of its piece
    # (the extractor simplifies each frame's dividers by 0.2 m, so frames disagree that much).
    api = pytest.importorskip("histrackmap.datasets.api")
    track_ids = pytest.importorskip("histrackmap.metrics.track_ids")
    from data_specs.common import points_to_list, poses_to_numpy
    from histrackmap.types import Roi

    scene = api.list_scenes("av2", av2_dataroot, "val")[0]
    extracted = api.extract_scene("av2", av2_dataroot, scene, "val")
    gt = track_ids.assign_gt_track_ids(extracted.frames, extracted.gt_instances, Roi())
    predictions = pa.table({
        "dataset": gt.column("dataset"), "scene_id": gt.column("scene_id"), "frame_index": gt.column("frame_index"),
        "class_id": gt.column("class_id"), "score": pa.array(np.ones(gt.num_rows, np.float32)),
        "track_id": gt.column("gt_track_id"), "points": gt.column("points"),
    })
    table = merge_scene(extracted.frames, predictions, MergeConfig(simplify_m=0.0))
    keys = sorted(set(zip(gt.column("class_id").to_pylist(), gt.column("gt_track_id").to_pylist())))
    assert table.num_rows == len(keys) >= 10
    assert sorted(set(table.column("class_id").to_pylist())) == [0, 1, 2]
    poses = dict(zip(extracted.frames.column("frame_index").to_pylist(),
                     poses_to_numpy(extracted.frames.column("local2global"))))
    observed: dict[tuple[int, int], list[np.ndarray]] = {}
    for frame, cls, track, points in zip(gt.column("frame_index").to_pylist(), gt.column("class_id").to_pylist(),
                                         gt.column("gt_track_id").to_pylist(), points_to_list(gt.column("points"))):
        observed.setdefault((cls, track), []).append(transform_points_2d(poses[frame], points))
    for (cls, track), geometry in zip(keys, to_shapely(table)):
        seen = shapely.union_all([shapely.linestrings(p) for p in observed[(cls, track)]])
        outline = geometry.exterior if cls == 0 else geometry
        samples = shapely.line_interpolate_point(outline, np.linspace(0, 1, 500), normalized=True)
        assert shapely.distance(samples, seen).max() < 0.1, (cls, track)
        points = shapely.points(np.concatenate(observed[(cls, track)]))
        assert shapely.distance(points, geometry).max() < 0.2, (cls, track)
    # ... and, scored, the default merge (0.5 m simplification) gives G-mAP >= 0.99 (docs/metrics.md example 4)
    metrics = pytest.importorskip("histrackmap.metrics.scene")
    from histrackmap.metrics.config import MetricsConfig

    scored = metrics.evaluate_scene(extracted.frames, gt, predictions, merge_scene(extracted.frames, predictions),
                                    MetricsConfig(metrics=("gmap",)))
    assert metrics.scene_report_metrics(scored)["GmAP"] >= 0.99
