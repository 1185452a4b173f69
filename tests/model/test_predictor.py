"""The `histrackmap` predictor on a tiny generated scene: a valid predictions table with track ids."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest
import torch

from data_specs import predictions as predictions_spec
from data_specs.common import points_to_list
from histrackmap.model.checkpoint import save_checkpoint
from histrackmap.model.config import ModelConfig
from histrackmap.model.inputs import ModelInputError
from histrackmap.model.model import HisTrackMap
from histrackmap.model.predictor import NetworkPredictor, cached_model, clear_cache, predict_scene
from histrackmap.predictors.base import Predictor, PredictorError, SceneInputs, check_scene_predictions
from histrackmap.types import ROI_100X50


def _checkpoint(tmp_path: Path, config: ModelConfig, **thresholds: float) -> Path:
    torch.manual_seed(0)
    path = tmp_path / "model.safetensors"
    save_checkpoint(path, HisTrackMap(dataclasses.replace(config, **thresholds)), data_fingerprint="test")
    return path


def test_every_query_is_written_and_the_kept_ones_carry_track_ids(tiny_scene, tmp_path: Path,
                                                                 config: ModelConfig) -> None:
    # Untrained scores sit near sigmoid(-4.6) = 0.01: thresholds below that keep every query (the duplicate
    # suppression off: untrained queries overlap)
    checkpoint = _checkpoint(tmp_path, config, tau_det=0.005, tau_track=0.005, duplicate_m=0.0)
    clear_cache()
    table = predict_scene(tiny_scene.frames, tiny_scene.dataroot, checkpoint)
    table = check_scene_predictions(predictions_spec.validate(table), tiny_scene.frames)
    frame_index = table.column("frame_index").to_numpy()
    ids = table.column("track_id").to_numpy()
    assert table.column("track_id").null_count == 0
    # frame t: its N_q detection queries plus the N_q tracks started in each earlier frame
    counts = np.bincount(frame_index)
    assert counts.tolist() == [config.num_queries * (t + 1) for t in range(6)]
    assert set(ids[frame_index == 0]) <= set(ids[frame_index == 1])  # tracks continue with their ids
    for t in range(6):
        assert len(set(ids[frame_index == t])) == counts[t]
    points = points_to_list(table.column("points"))
    assert all(p.shape == (config.num_points, 2) for p in points)
    stacked = np.stack(points)
    assert np.abs(stacked[..., 0]).max() <= 30.0 and np.abs(stacked[..., 1]).max() <= 15.0
    scores = table.column("score").to_numpy()
    assert ((scores > 0.005) & (scores < 1.0)).all()
    assert set(pc.unique(table.column("scene_id")).to_pylist()) == {"tiny-0001"}


def test_the_network_behind_the_predict_stages_interface(tiny_scene, tmp_path: Path, config: ModelConfig) -> None:
    """`NetworkPredictor` gives `predict_scene`'s table, notes where it ran, refuses a scene without images."""
    checkpoint = _checkpoint(tmp_path, config)
    predictor = NetworkPredictor(checkpoint, roi=config.roi, device="cpu", threads=1)
    assert isinstance(predictor, Predictor) and predictor.name == "histrackmap" and not predictor.needs_gt
    made = predictor.predict_scene(SceneInputs(tiny_scene.frames, dataroot=tiny_scene.dataroot))
    assert made.notes == {"device": "cpu"} and torch.get_num_threads() == 1
    assert made.predictions.equals(predict_scene(tiny_scene.frames, tiny_scene.dataroot, checkpoint))
    with pytest.raises(PredictorError, match=r"needs the dataset root .*\(scene tiny-0001\)"):
        predictor.predict_scene(SceneInputs(tiny_scene.frames))
    with pytest.raises(ValueError, match="the run uses 100x50"):
        NetworkPredictor(checkpoint, roi=ROI_100X50).predict_scene(SceneInputs(tiny_scene.frames, dataroot=tiny_scene.dataroot))


def test_queries_below_the_thresholds_are_written_without_a_track_id(tiny_scene, tmp_path: Path,
                                                                     config: ModelConfig) -> None:
    """As MapTracker's post_process(thr=0): every query of every frame, so mAP can rank them; with
    the paper's thresholds an untrained network (scores ~0.01) keeps no track."""
    table = predict_scene(tiny_scene.frames, tiny_scene.dataroot, _checkpoint(tmp_path, config))
    assert table.schema.equals(predictions_spec.SCHEMA, check_metadata=False)
    assert np.bincount(table.column("frame_index").to_numpy()).tolist() == [config.num_queries] * 6
    assert table.column("track_id").null_count == table.num_rows
    assert (table.column("score").to_numpy() < 0.4).all()


def test_the_model_is_loaded_once_per_checkpoint_version(tmp_path: Path, config: ModelConfig) -> None:
    clear_cache()
    checkpoint = _checkpoint(tmp_path, config)
    first, _ = cached_model(checkpoint)
    assert cached_model(checkpoint)[0] is first
    stat = checkpoint.stat()
    os.utime(checkpoint, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    assert cached_model(checkpoint)[0] is not first


def test_a_checkpoint_for_another_roi_is_refused(tiny_scene, tmp_path: Path, config: ModelConfig) -> None:
    with pytest.raises(ValueError, match="60x30 ROI, the run uses 100x50"):
        predict_scene(tiny_scene.frames, tiny_scene.dataroot, _checkpoint(tmp_path, config), roi=ROI_100X50)


def test_a_missing_image_names_scene_frame_and_camera(tiny_scene, tmp_path: Path, config: ModelConfig) -> None:
    with pytest.raises(ModelInputError, match="scene tiny-0001 frame 0 camera CAM_FRONT"):
        predict_scene(tiny_scene.frames, tmp_path / "nowhere", _checkpoint(tmp_path, config))
