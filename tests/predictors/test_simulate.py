"""The GT perception simulator: seeded, exact at level 0, monotone in every degradation knob."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pyarrow as pa
import pytest

from data_specs import gt_instances as gt_spec
from data_specs.common import points_to_arrow
from histrackmap.geometry.polyline import polyline_length, resample_polyline
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.predictors import Predictor, PredictorError, SceneInputs
from histrackmap.predictors.simulate import (
    NOISE_LEVELS, SimulateConfig, SimulatePredictor, noise_level, simulate_scene,
)
from histrackmap.predictors.tables import frames_table

SCENE = "sim-scene"
N_FRAMES = 12


def scene(with_ids: bool = True) -> tuple[pa.Table, pa.Table]:
    """12 frames; per frame two dividers, a boundary with a bend and a closed crossing (4 tracks)."""
    poses = np.stack([se2_matrix(0.0, float(i), 0.0) for i in range(N_FRAMES)])
    frames = frames_table("av2", SCENE, poses)
    rows = {"frame": [], "cls": [], "pts": [], "track": []}
    for i in range(N_FRAMES):
        shift = -0.5 * i  # elements drift backwards as the ego drives
        elements = [
            (1, np.array([[-25.0, 1.75], [25.0, 1.75]]), 10),
            (1, np.array([[-25.0, -1.75], [0.0, -1.75], [25.0, -1.5]]), 11),
            (2, np.array([[-28.0, -6.0], [5.0, -6.0], [20.0, -12.0]]), 12),
            (0, np.array([[8.0, -3.0], [12.0, -3.0], [12.0, 3.0], [8.0, 3.0], [8.0, -3.0]]), 13),
        ]
        for class_id, line, track in elements:
            rows["frame"].append(i)
            rows["cls"].append(class_id)
            rows["pts"].append(line + [shift, 0.0])
            rows["track"].append(track)
    n = len(rows["frame"])
    gt = pa.table({
        "dataset": pa.array(["av2"] * n), "scene_id": pa.array([SCENE] * n),
        "frame_index": pa.array(np.array(rows["frame"], dtype=np.int32)),
        "class_id": pa.array(np.array(rows["cls"], dtype=np.int8)),
        "points": points_to_arrow(rows["pts"]),
        "gt_track_id": pa.array(rows["track"] if with_ids else [None] * n, type=pa.int64()),
    })
    return frames, gt_spec.validate(gt.cast(gt_spec.SCHEMA))


def points_of(table: pa.Table) -> np.ndarray:
    return np.array(table.column("points").to_pylist())  # (N, 20, 2): every output has num_points points


def test_same_seed_same_table_and_another_seed_differs():
    frames, gt = scene()
    config = noise_level(2, seed=4)
    first = simulate_scene(frames, gt, config)
    assert simulate_scene(frames, gt, config).equals(first)
    assert not simulate_scene(frames, gt, replace(config, seed=5)).equals(first)


def test_level_zero_is_the_gt_resampled_to_20_points():
    frames, gt = scene()
    out = simulate_scene(frames, gt, noise_level(0))
    assert len(out) == len(gt)
    expected = np.stack([resample_polyline(np.asarray(p), 20) for p in gt.column("points").to_pylist()])
    np.testing.assert_allclose(points_of(out), expected, atol=1e-9)
    assert out.column("track_id").to_pylist() == gt.column("gt_track_id").to_pylist()
    np.testing.assert_allclose(out.column("score").to_numpy(), 0.9, rtol=1e-6)
    assert out.column("class_id").to_pylist() == gt.column("class_id").to_pylist()


def test_more_point_noise_gives_a_larger_mean_point_error():
    frames, gt = scene()
    exact = points_of(simulate_scene(frames, gt, SimulateConfig()))
    errors = []
    for sigma in (0.0, 0.05, 0.2, 0.5, 1.0):
        noisy = points_of(simulate_scene(frames, gt, SimulateConfig(point_sigma_m=sigma, offset_sigma_m=sigma / 2)))
        errors.append(float(np.linalg.norm(noisy - exact, axis=-1).mean()))
    assert errors[0] == 0.0
    assert all(a < b for a, b in zip(errors, errors[1:]))
    # Gaussian per axis: mean distance of the point noise alone is sigma * sqrt(pi / 2) ~ 1.25 sigma.
    only_points = points_of(simulate_scene(frames, gt, SimulateConfig(point_sigma_m=0.5)))
    assert float(np.linalg.norm(only_points - exact, axis=-1).mean()) == pytest.approx(0.5 * np.sqrt(np.pi / 2), rel=0.1)


def test_dropping_removes_nested_sets_of_instances():
    frames, gt = scene()
    kept = []
    for prob in (0.0, 0.1, 0.3, 0.6, 1.0):
        out = simulate_scene(frames, gt, SimulateConfig(drop_prob=prob))
        kept.append(set(zip(out.column("frame_index").to_pylist(), out.column("track_id").to_pylist())))
    assert len(kept[0]) == len(gt) and len(kept[-1]) == 0
    assert all(later <= earlier for earlier, later in zip(kept, kept[1:]))
    assert len(kept[1]) > len(kept[3])


def test_false_positives_grow_with_the_rate_and_stay_in_the_roi():
    frames, gt = scene()
    counts = []
    for rate in (0.0, 0.5, 2.0, 8.0):
        out = simulate_scene(frames, gt, SimulateConfig(fp_per_frame=rate))
        counts.append(len(out) - len(gt))
        is_fp = np.array(out.column("track_id").to_pylist()) > 13
        points = points_of(out)[is_fp]
        assert np.all(np.abs(points[..., 0]) <= 30.0) and np.all(np.abs(points[..., 1]) <= 15.0)
    assert counts[0] == 0 and all(a <= b for a, b in zip(counts, counts[1:])) and counts[-1] > counts[1]
    # Roughly Poisson: 8 per frame over 12 frames.
    assert 60 <= counts[-1] <= 130
    fp = simulate_scene(frames, gt, SimulateConfig(fp_per_frame=8.0))
    fp_ids = [t for t in fp.column("track_id").to_pylist() if t > 13]
    assert len(fp_ids) == counts[-1] and len(set(fp_ids)) == len(fp_ids)  # one fresh id each


def test_truncation_shortens_open_polylines_and_leaves_crossings_closed():
    frames, gt = scene()
    full = simulate_scene(frames, gt, SimulateConfig())
    cut = simulate_scene(frames, gt, SimulateConfig(truncate_prob=1.0, truncate_max_fraction=0.5))
    lengths_full = np.array([polyline_length(np.asarray(p)) for p in full.column("points").to_pylist()])
    lengths_cut = np.array([polyline_length(np.asarray(p)) for p in cut.column("points").to_pylist()])
    crossing = np.array(cut.column("class_id").to_pylist()) == 0
    np.testing.assert_allclose(lengths_cut[crossing], lengths_full[crossing])
    assert np.all(lengths_cut[~crossing] <= lengths_full[~crossing] + 1e-9)
    assert np.all(lengths_cut[~crossing] >= 0.5 * lengths_full[~crossing] - 1e-9)
    assert (lengths_cut[~crossing] < 0.9 * lengths_full[~crossing]).any()
    closed = points_of(simulate_scene(frames, gt, SimulateConfig(point_sigma_m=0.3)))[crossing]
    np.testing.assert_array_equal(closed[:, 0], closed[:, -1])


def test_id_switches_split_gt_tracks_into_consecutive_pieces():
    frames, gt = scene()
    out = simulate_scene(frames, gt, SimulateConfig(id_switch_prob=0.3))
    ids = np.array(out.column("track_id").to_pylist())
    gt_ids = ids % 14  # stride = max gt id + 1 = 14: the gt id is recoverable
    assert set(gt_ids.tolist()) == {10, 11, 12, 13}
    assert len(set(ids.tolist())) > 4
    frames_of_rows = np.array(out.column("frame_index").to_pylist())
    for track in {10, 11, 12, 13}:
        sequence = ids[gt_ids == track][np.argsort(frames_of_rows[gt_ids == track], kind="stable")]
        # Piecewise constant: once an id is left it never comes back.
        changes = np.flatnonzero(sequence[1:] != sequence[:-1])
        assert len(set(sequence.tolist())) == len(changes) + 1


def test_track_ids_null_on_request_or_without_gt_ids():
    frames, gt = scene()
    assert simulate_scene(frames, gt, SimulateConfig(emit_track_ids=False)).column("track_id").null_count == len(gt)
    frames, gt_no_ids = scene(with_ids=False)
    out = simulate_scene(frames, gt_no_ids, noise_level(1))
    tp_rows = len(out) - sum(1 for t in out.column("track_id").to_pylist() if t is not None)
    assert tp_rows > 0.8 * len(gt)  # true positives have no id; false positives get fresh ids


def test_presets_and_config_serialise_and_validate():
    assert sorted(NOISE_LEVELS) == [0, 1, 2, 3]
    for level in range(4):
        json.dumps(noise_level(level).to_dict())
    assert noise_level(3).point_sigma_m > noise_level(2).point_sigma_m > noise_level(1).point_sigma_m > 0
    with pytest.raises(ValueError, match="noise level"):
        noise_level(4)
    with pytest.raises(ValueError, match="drop_prob"):
        SimulateConfig(drop_prob=1.5)
    with pytest.raises(ValueError, match="point_sigma_m"):
        SimulateConfig(point_sigma_m=-1.0)


def test_simulate_predictor_behind_the_interface():
    frames, gt = scene()
    predictor = SimulatePredictor(noise_level(1, seed=2))
    assert isinstance(predictor, Predictor) and predictor.needs_gt and predictor.name == "simulate"
    made = predictor.predict_scene(SceneInputs(frames, gt_instances=gt))
    assert made.predictions.equals(simulate_scene(frames, gt, noise_level(1, seed=2))) and made.notes == {}
    with pytest.raises(PredictorError, match="needs the scene's gt_instances"):
        predictor.predict_scene(SceneInputs(frames))
    with pytest.raises(PredictorError, match="not a frame"):
        simulate_scene(frames.slice(0, 5), gt, SimulateConfig())
