"""`track_scene` on synthetic drives: ids kept over a drive, ended by low scores or gaps, model ids kept."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import shapely

from histrackmap.geometry.polyline import resample_polyline
from histrackmap.geometry.se3 import inverse_se3, se2_matrix, transform_points_2d
from histrackmap.predictors.tables import frames_table, predictions_table
from histrackmap.tracking import TrackerConfig, track_scene
from histrackmap.types import MapClass

SCENE = "scene-test"


def drive_straight(n_frames: int, step_m: float = 1.0, yaw_step_rad: float = 0.0) -> np.ndarray:
    """local2global poses of an ego driving `step_m` per frame, turning `yaw_step_rad` per frame."""
    poses, pose = [], np.eye(4)
    for _ in range(n_frames):
        poses.append(pose.copy())
        pose = pose @ se2_matrix(yaw_step_rad, step_m, 0.0)
    return np.stack(poses)


def observe(poses: np.ndarray, world: list[tuple[int, np.ndarray]], scores=0.9, skip=()) -> pa.Table:
    """What a perfect model sees: each world polyline in each frame's local frame, clipped to the ROI.

    `scores[frame, element]` (or one number); `skip` holds (frame, element) pairs left out.
    """
    scores = np.broadcast_to(np.asarray(scores, dtype=np.float64), (len(poses), len(world)))
    rows = {"frame": [], "cls": [], "score": [], "pts": []}
    for frame, local2global in enumerate(poses):
        global2local = inverse_se3(local2global)
        for element, (class_id, line_global) in enumerate(world):
            if (frame, element) in skip:
                continue
            local = transform_points_2d(global2local, line_global)
            clipped = shapely.clip_by_rect(shapely.LineString(local), -30, -15, 30, 15)
            if clipped.is_empty or clipped.length < 1.0:
                continue
            rows["frame"].append(frame)
            rows["cls"].append(class_id)
            rows["score"].append(scores[frame, element])
            rows["pts"].append(resample_polyline(np.asarray(clipped.coords), 20))
    return predictions_table("av2", SCENE, rows["frame"], rows["cls"], rows["score"], rows["pts"])


def frames_for(poses: np.ndarray) -> pa.Table:
    return frames_table("av2", SCENE, poses)


def ids_by_frame(table: pa.Table) -> list[tuple[int, int]]:
    return list(zip(table.column("frame_index").to_pylist(), table.column("track_id").to_pylist()))


DIVIDER = np.array([[-20.0, 2.0], [100.0, 2.0]])


def test_a_straight_divider_over_20_frames_keeps_one_id():
    poses = drive_straight(20, 1.0)
    out = track_scene(frames_for(poses), observe(poses, [(1, DIVIDER)]), TrackerConfig())
    assert len(out) == 20
    assert set(out.column("track_id").to_pylist()) == {0}


def test_three_elements_on_a_turning_drive_keep_three_ids():
    poses = drive_straight(30, 2.0, np.deg2rad(2.0))
    arc = np.array([[30.0 * np.sin(t), 30.0 * (1 - np.cos(t))] for t in np.linspace(-0.3, 2.0, 80)])
    world = [(1, arc + [0.0, 1.75]), (2, arc * 1.1 + [0.0, -4.0]), (1, arc * 0.95 + [0.0, 5.0])]
    predictions = observe(poses, world)
    out = track_scene(frames_for(poses), predictions, TrackerConfig())
    assert len(out) == len(predictions)
    # Rows come out in input order: element k of each frame keeps the same id all along.
    by_element: dict[int, set[int]] = {}
    element_of_row = []
    for frame in range(len(poses)):
        seen = [k for k in range(3)
                if shapely.clip_by_rect(shapely.LineString(transform_points_2d(inverse_se3(poses[frame]), world[k][1])),
                                        -30, -15, 30, 15).length >= 1.0]
        element_of_row.extend(seen)
    for element, track in zip(element_of_row, out.column("track_id").to_pylist()):
        by_element.setdefault(element, set()).add(track)
    assert all(len(ids) == 1 for ids in by_element.values())
    assert len(set.union(*by_element.values())) == 3


def test_a_low_score_frame_ends_the_track_and_a_new_id_follows():
    poses = drive_straight(20, 1.0)
    scores = np.full((20, 1), 0.9)
    scores[10, 0] = 0.45  # matched, but below tau_track = 0.5: its last observation
    out = track_scene(frames_for(poses), observe(poses, [(1, DIVIDER)], scores), TrackerConfig())
    ids = ids_by_frame(out)
    assert [t for f, t in ids if f <= 10] == [0] * 11
    assert [t for f, t in ids if f > 10] == [1] * 9


def test_a_missing_frame_ends_the_track():
    poses = drive_straight(20, 1.0)
    out = track_scene(frames_for(poses), observe(poses, [(1, DIVIDER)], skip={(7, 0)}), TrackerConfig())
    ids = ids_by_frame(out)
    assert 7 not in [f for f, _ in ids]
    assert {t for f, t in ids if f < 7} == {0} and {t for f, t in ids if f > 7} == {1}


def test_a_grace_period_bridges_missing_frames_up_to_its_length():
    poses = drive_straight(20, 1.0)
    frames = frames_for(poses)
    one_gap = observe(poses, [(1, DIVIDER)], skip={(7, 0)})
    ids = ids_by_frame(track_scene(frames, one_gap, TrackerConfig(max_missed_frames=1)))
    assert {t for _, t in ids} == {0} and len(ids) == 19
    # two missing frames in a row outlast a grace of 1 but not of 2; the map (score 0.9, decayed
    # 0.95 per frame) is still above tau_map after two frames, so the track is found again
    two_gaps = observe(poses, [(1, DIVIDER)], skip={(7, 0), (8, 0)})
    ids = ids_by_frame(track_scene(frames, two_gaps, TrackerConfig(max_missed_frames=1)))
    assert {t for f, t in ids if f < 7} == {0} and {t for f, t in ids if f > 8} == {1}
    ids = ids_by_frame(track_scene(frames, two_gaps, TrackerConfig(max_missed_frames=2)))
    assert {t for _, t in ids} == {0}
    with pytest.raises(ValueError, match="max_missed_frames"):
        TrackerConfig(max_missed_frames=-1)


def test_scores_below_the_thresholds_never_reach_the_tracker_and_are_kept_null_or_dropped():
    poses = drive_straight(6, 1.0)
    scores = np.array([[0.3], [0.35], [0.45], [0.9], [0.2], [0.9]])
    predictions = observe(poses, [(1, DIVIDER)], scores)
    # Association cells below tau_map's 0.5. The tracker sees scores >= min(tau_det, tau_track) = 0.4
    # only: frames 0, 1 and 4 stay untracked. Frame 2 starts track 0 (0.45 >= tau_det), frame 3
    # continues it, nothing matches it in frame 4 so it ends, frame 5 starts track 1.
    config = TrackerConfig(tau_assoc=0.3)
    assert config.input_score_min == pytest.approx(0.4)
    kept = track_scene(frames_for(poses), predictions, config)
    assert ids_by_frame(kept) == [(0, None), (1, None), (2, 0), (3, 0), (4, None), (5, 1)]
    dropped = track_scene(frames_for(poses), predictions, TrackerConfig(tau_assoc=0.3, keep_untracked=False))
    assert ids_by_frame(dropped) == [(2, 0), (3, 0), (5, 1)]
    # min_score=0 feeds every row (the paper's rule on the network's own queries): the 0.2 of frame 4
    # is matched, under tau_track, so it is the track's last observation.
    everything = TrackerConfig(tau_assoc=0.3, min_score=0.0, keep_untracked=False)
    assert ids_by_frame(track_scene(frames_for(poses), predictions, everything)) == [(2, 0), (3, 0), (4, 0), (5, 1)]
    # With the default (association on docs/model.md's valid cells, M > tau_map = 0.5), a track born at
    # 0.45 has no valid cell to be found by in frame 3: frame 3 starts track 1 instead.
    default = track_scene(frames_for(poses), predictions, TrackerConfig())
    assert ids_by_frame(default) == [(0, None), (1, None), (2, 0), (3, 1), (4, None), (5, 2)]


def test_noise_queries_of_an_every_query_file_do_not_take_over_a_track():
    # A file that writes every query: the divider at 0.83 in every frame but frame 5, and a noise
    # query at 0.03 on a piece of it in every frame. With a grace of one frame the track survives
    # the gap; fed to the tracker, the 0.03 query of frame 5 would be the track's only match,
    # under tau_track, so it would end the track (and carry its id into C-mAP).
    poses = drive_straight(10, 1.0)
    good = observe(poses, [(1, DIVIDER)], scores=0.83, skip={(5, 0)})
    noise = observe(poses, [(1, np.array([[5.0, 2.0], [15.0, 2.0]]))], scores=0.03)
    table = pa.concat_tables([good, noise]).sort_by([("frame_index", "ascending"), ("score", "descending")])

    def ids(config: TrackerConfig) -> tuple[list, list]:
        out = track_scene(frames_for(poses), table, config)
        pairs = list(zip(out.column("score").to_pylist(), out.column("track_id").to_pylist()))
        return [t for s, t in pairs if s > 0.5], [t for s, t in pairs if s < 0.5]

    good_ids, noise_ids = ids(TrackerConfig(max_missed_frames=1))
    assert good_ids == [0] * 9 and noise_ids == [None] * 10
    good_ids, noise_ids = ids(TrackerConfig(max_missed_frames=1, min_score=0.0))  # every row fed
    assert good_ids == [0] * 5 + [1] * 4 and noise_ids[5] == 0


def test_association_prefers_the_higher_score_of_two_predictions_on_one_track():
    # Frames 0-4: one divider at y = 2. From frame 1 on, a second prediction of it: a stub lying
    # inside the track's cells (overlap coefficient 1.0) at 0.6, while the full line at 0.95 is
    # drawn one cell (0.6 m) aside (overlap coefficient about 2/3). Overlap alone picks the stub;
    # overlap x score picks the line, which keeps the track; the stub starts its own.
    poses = drive_straight(5, 1.0)
    line = observe(poses, [(1, DIVIDER)], scores=0.95)
    shifted = observe(poses, [(1, DIVIDER + [0.0, 0.6])], scores=0.95)
    first = line.filter(pa.compute.equal(line.column("frame_index"), 0))
    later = shifted.filter(pa.compute.greater(shifted.column("frame_index"), 0))
    stub = observe(poses, [(1, np.array([[0.0, 2.0], [12.0, 2.0]]))], scores=0.6)
    stub = stub.filter(pa.compute.greater(stub.column("frame_index"), 0))
    table = pa.concat_tables([first, stub, later]).sort_by([("frame_index", "ascending")])
    out = track_scene(frames_for(poses), table, TrackerConfig())
    rows = list(zip(out.column("frame_index").to_pylist(), out.column("score").to_pylist(),
                    out.column("track_id").to_pylist()))
    assert [t for f, s, t in rows if s > 0.9] == [0] * 5
    assert all(t != 0 for f, s, t in rows if s < 0.9)


def test_classes_are_tracked_separately():
    poses = drive_straight(5, 1.0)
    world = [(int(MapClass.DIVIDER), DIVIDER), (int(MapClass.BOUNDARY), DIVIDER)]  # same place, two classes
    out = track_scene(frames_for(poses), observe(poses, world), TrackerConfig())
    pairs = set(zip(out.column("class_id").to_pylist(), out.column("track_id").to_pylist()))
    assert pairs == {(1, 0), (2, 1)}


def test_two_parallel_dividers_keep_their_ids_when_listed_in_swapped_order():
    poses = drive_straight(12, 1.5)
    world = [(1, DIVIDER), (1, DIVIDER + [0.0, 3.5])]
    predictions = observe(poses, world)
    # Reverse the two rows of every odd frame (rows stay grouped by frame).
    order = []
    for frame in range(12):
        rows = [2 * frame, 2 * frame + 1]
        order.extend(rows[::-1] if frame % 2 else rows)
    swapped = predictions.take(pa.array(order))
    out = track_scene(frames_for(poses), swapped, TrackerConfig())
    y_mean = [float(np.mean(np.asarray(p)[:, 1])) for p in out.column("points").to_pylist()]
    ids = out.column("track_id").to_pylist()
    assert {t for t, y in zip(ids, y_mean) if y < 3.75} == {0}
    assert {t for t, y in zip(ids, y_mean) if y > 3.75} == {1}


def test_model_track_ids_are_kept_and_own_ids_start_above_them():
    poses = drive_straight(8, 1.0)
    world = [(1, DIVIDER), (2, DIVIDER + [0.0, -5.0])]
    predictions = observe(poses, world)
    divider_rows = pa.compute.equal(predictions.column("class_id"), 1).to_numpy(zero_copy_only=False)
    model_ids = pa.array(np.where(divider_rows, 41, -1), mask=~divider_rows, type=pa.int64())
    mixed = predictions.set_column(predictions.schema.get_field_index("track_id"), "track_id", model_ids)
    # Even with scores far below the thresholds, the model's id is kept.
    low = mixed.set_column(mixed.schema.get_field_index("score"), "score",
                           pa.array(np.where(divider_rows, 0.1, 0.9).astype(np.float32)))
    out = track_scene(frames_for(poses), low, TrackerConfig())
    pairs = set(zip(out.column("class_id").to_pylist(), out.column("track_id").to_pylist()))
    assert pairs == {(1, 41), (2, 42)}


def test_pose_noise_at_zero_changes_nothing_and_noise_is_seeded():
    poses = drive_straight(25, 2.0, np.deg2rad(1.5))
    world = [(1, DIVIDER), (2, DIVIDER + [0.0, -4.0]), (1, DIVIDER + [0.0, 5.5])]
    rng = np.random.default_rng(5)
    predictions = observe(poses, world, scores=rng.uniform(0.45, 1.0, size=(25, 3)))
    frames = frames_for(poses)
    base = track_scene(frames, predictions, TrackerConfig())
    assert track_scene(frames, predictions, TrackerConfig(seed=123, pose_noise_t_m=0.0, pose_noise_r_rad=0.0)).equals(base)
    noisy = TrackerConfig(pose_noise_t_m=0.2, pose_noise_r_rad=0.02, seed=7)
    assert track_scene(frames, predictions, noisy).equals(track_scene(frames, predictions, noisy))


def test_strong_pose_noise_degrades_tracking_of_a_thin_element():
    # A line across the road (x = 20, |y| <= 10) seen while driving 1 m per frame: noise of 3 m
    # per frame throws its history map off it, so the track is lost again and again.
    poses = drive_straight(20, 1.0)
    predictions = observe(poses, [(2, np.array([[20.0, -10.0], [20.0, 10.0]]))])
    frames = frames_for(poses)
    clean = track_scene(frames, predictions, TrackerConfig())
    noisy = track_scene(frames, predictions, TrackerConfig(pose_noise_t_m=3.0, pose_noise_r_rad=0.2, seed=1))
    assert len(set(clean.column("track_id").to_pylist())) == 1
    assert len(set(noisy.column("track_id").to_pylist())) > 3


def test_mismatched_tables_raise_clear_errors():
    poses = drive_straight(3, 1.0)
    predictions = observe(poses, [(1, DIVIDER)])
    with pytest.raises(ValueError, match="frame_index 2 is not a frame"):
        track_scene(frames_for(poses[:2]), predictions, TrackerConfig())
    other = frames_table("av2", "another-scene", poses)
    with pytest.raises(ValueError, match="scene"):
        track_scene(other, predictions, TrackerConfig())
    doubled = pa.concat_tables([predictions, predictions]).sort_by("frame_index")
    doubled = doubled.set_column(doubled.schema.get_field_index("track_id"), "track_id",
                                 pa.array([5] * len(doubled), type=pa.int64()))
    with pytest.raises(ValueError, match="model track id 5 appears on two predictions"):
        track_scene(frames_for(poses), doubled, TrackerConfig())


def test_config_validates_itself_and_serialises():
    with pytest.raises(ValueError, match="decay_lambda"):
        TrackerConfig(decay_lambda=1.5)
    with pytest.raises(ValueError, match="min_overlap"):
        TrackerConfig(min_overlap=0.0)
    with pytest.raises(ValueError, match="pose noise"):
        TrackerConfig(pose_noise_t_m=-0.1)
    as_dict = TrackerConfig().to_dict()
    assert as_dict["decay_lambda"] == 0.95 and as_dict["grid"] == {"x_extent_m": 60.0, "y_extent_m": 30.0, "cell_m": 0.6}


def test_empty_predictions_give_an_empty_table():
    poses = drive_straight(3, 1.0)
    empty = observe(poses, [(1, DIVIDER)]).slice(0, 0)
    assert len(track_scene(frames_for(poses), empty, TrackerConfig())) == 0
