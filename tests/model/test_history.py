"""History maps through the network's track-state path, checked by hand (paper Sec. 3.2)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from histrackmap.geometry.se3 import se2_matrix
from histrackmap.model.config import ModelConfig
from histrackmap.model.geometry import normalize_points
from histrackmap.model.history import rasterize_instances, update_history
from histrackmap.model.model import FrameInputs, HisTrackMap, Selection, TrackState


def _raster_by_hand(points_m: np.ndarray, closed: bool, thickness: int) -> np.ndarray:
    """cv2 directly on pixel coordinates col = (x + 30) / 3 - 0.5, row = (y + 15) / 3 - 0.5 (3 m cells)."""
    canvas = np.zeros((10, 20), dtype=np.uint8)
    pixels = np.stack([(points_m[:, 0] + 30.0) / 3.0 - 0.5, (points_m[:, 1] + 15.0) / 3.0 - 0.5], axis=-1)
    cv2.polylines(canvas, [np.round(pixels * 16).astype(np.int32)], closed, 1, thickness=thickness,
                  lineType=cv2.LINE_8, shift=4)
    return canvas.astype(np.float32)


def _one_track_state(config: ModelConfig) -> TrackState:
    history = np.zeros((1, 10, 20), dtype=np.float32)
    history[0, 4, 3:9] = 0.8  # valid (> tau_map 0.5)
    history[0, 6, 3:9] = 0.3  # decays, not valid
    line = torch.stack([torch.linspace(-12.0, 12.0, config.num_points), torch.zeros(config.num_points)], dim=-1)
    return TrackState(track_ids=np.array([5]), class_ids=torch.tensor([1]),
                      queries=torch.randn(1, config.decoder_channels), points=normalize_points(line, config.roi)[None],
                      history=history, bev=None, next_id=6)


@pytest.mark.parametrize("forward_m", [0.0, 3.0])
def test_update_rule_by_hand(config: ModelConfig, make_cameras, forward_m: float) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config).eval()
    state = _one_track_state(config)
    motion = np.linalg.inv(se2_matrix(0.0, forward_m, 0.0))  # ego moved forward_m: content moves back
    inputs = FrameInputs(torch.randn(2, 3, config.image_height, config.image_width), make_cameras(2), motion)
    with torch.no_grad():
        output = model.run_frame(inputs, state)
    shift = int(forward_m / 3.0)
    warped = np.zeros((10, 20), dtype=np.float32)
    warped[:, :20 - shift] = state.history[0][:, shift:]
    assert np.allclose(output.warped_history[0], warped, atol=1e-6)
    assert np.array_equal(output.valid[0], warped > 0.5)

    selection = Selection(keep_detection=np.eye(1, config.num_queries, 0, dtype=bool)[0], keep_track=np.array([True]))
    new_state, chosen = model.next_state(output, selection)
    assert chosen.tolist() == [config.num_queries, 0]  # kept track first, then the newborn
    assert new_state.track_ids.tolist() == [5, 6] and new_state.next_id == 7

    points = output.decoder.points[-1].numpy() * np.array([60.0, 30.0]) - np.array([30.0, 15.0])
    classes = output.decoder.logits[-1].argmax(-1).numpy()
    scores = output.decoder.scores.numpy()
    k = config.num_queries  # the track query
    raster = _raster_by_hand(points[k], classes[k] == 0, config.history_thickness_px)
    assert raster.sum() > 0
    expected = np.maximum(0.95 * warped, raster * scores[k])  # M = max(lambda M_w, Raster(P) S)
    assert np.allclose(new_state.history[0], expected, atol=1e-6)
    newborn = _raster_by_hand(points[0], classes[0] == 0, config.history_thickness_px) * scores[0]
    assert np.allclose(new_state.history[1], newborn, atol=1e-6)
    # the track's next reference points are its decoded points; its class is the argmax
    assert torch.equal(new_state.points[0], output.decoder.points[-1][k])
    assert new_state.class_ids.tolist() == [int(classes[k]), int(classes[0])]


def test_a_lost_track_loses_its_map(config: ModelConfig, make_cameras) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config).eval()
    state = _one_track_state(config)
    inputs = FrameInputs(torch.randn(2, 3, config.image_height, config.image_width), make_cameras(2), np.eye(4))
    with torch.no_grad():
        output = model.run_frame(inputs, state)
    new_state, chosen = model.next_state(output, Selection(np.zeros(config.num_queries, bool), np.array([False])))
    assert len(new_state) == 0 and new_state.history.shape == (0, 10, 20) and len(chosen) == 0


def test_selection_uses_tau_det_and_tau_track(config: ModelConfig, make_cameras) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config).eval()
    state = _one_track_state(config)
    inputs = FrameInputs(torch.randn(2, 3, config.image_height, config.image_width), make_cameras(2), np.eye(4))
    with torch.no_grad():
        # class logits of the last layer set by hand: sigmoid(0) = 0.5 >= tau_track, sigmoid(-0.2) ~ 0.45
        model.decoder.class_heads[-1].weight.zero_()
        bias = torch.full((3,), -0.2)
        model.decoder.class_heads[-1].bias.copy_(bias)
        output = model.run_frame(inputs, state)
    selection = model.select(output)
    assert selection.keep_detection.all()  # 0.45 >= tau_det 0.4
    assert not selection.keep_track.any()  # 0.45 < tau_track 0.5


def test_explicit_propagation_of_reference_points(config: ModelConfig, make_cameras) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config).eval()
    state = _one_track_state(config)
    seen = {}
    model.decoder.register_forward_pre_hook(lambda module, args: seen.update(references=args[2].clone()))
    motion = np.linalg.inv(se2_matrix(0.1, 2.0, -1.0))
    inputs = FrameInputs(torch.randn(2, 3, config.image_height, config.image_width), make_cameras(2), motion)
    with torch.no_grad():
        model.run_frame(inputs, state)
    metres = seen["references"][0].numpy() * np.array([60.0, 30.0]) - np.array([30.0, 15.0])
    line = np.stack([np.linspace(-12.0, 12.0, config.num_points), np.zeros(config.num_points)], axis=-1)
    expected = line @ motion[:2, :2].T + motion[:2, 3]
    assert np.allclose(metres, expected, atol=1e-4)


def test_update_history_helper_keeps_tracks_then_newborns() -> None:
    warped = np.full((2, 2, 2), 0.5, dtype=np.float32)
    rasters = np.array([[[1, 0], [0, 0]], [[0, 1], [0, 0]]], dtype=np.float32)
    out = update_history(warped, np.array([False, True]), rasters, np.array([0.9, 0.2], dtype=np.float32),
                         rasters[:1], np.array([0.7], dtype=np.float32), 0.95)
    assert np.allclose(out, [[[0.475, 0.475], [0.475, 0.475]], [[0.7, 0.0], [0.0, 0.0]]])
    ped = rasterize_instances(ModelConfig.tiny().grid, np.array([[[-3.0, -3.0], [3.0, -3.0], [3.0, 3.0], [-3.0, 3.0],
                                                                  [-3.0, -3.0]]]), np.array([0]), thickness_px=1)
    assert ped[0].sum() > 0 and ped[0][12, 25] == 0  # the outline, not the filled square


def test_track_points_that_left_the_roi_are_clamped_inside_its_edge(config: ModelConfig, make_cameras) -> None:
    import dataclasses

    edge = dataclasses.replace(config, track_reference_margin=0.0)
    margined = dataclasses.replace(config, track_reference_margin=0.01)
    seen: dict[str, torch.Tensor] = {}
    for cfg, name in ((edge, "edge"), (margined, "margin")):
        torch.manual_seed(0)
        model = HisTrackMap(cfg).eval()
        model.decoder.register_forward_pre_hook(lambda module, args, name=name: seen.update({name: args[2].clone()}))
        motion = np.linalg.inv(se2_matrix(0.0, 25.0, 0.0))  # the ego drove 25 m: the line's back half leaves the ROI
        inputs = FrameInputs(torch.randn(2, 3, cfg.image_height, cfg.image_width), make_cameras(2), motion)
        with torch.no_grad():
            model.run_frame(inputs, _one_track_state(cfg))
    # the line ran from x = -12 to 12 m: moved to -37 .. -13 m, its points left of -30 m are outside
    outside = seen["edge"][0, :, 0] <= 0.0
    assert outside.sum() > 0 and (seen["edge"][0, outside, 0] == 0.0).all()
    assert torch.allclose(seen["margin"][0, outside, 0], torch.tensor(0.01))
    inside = seen["edge"][0, :, 0] >= 0.01
    assert inside.sum() > 0 and torch.equal(seen["margin"][0, inside], seen["edge"][0, inside])
    # what the margin buys: the refinement's gradient at the clamped reference (sigmoid' of its logit)
    from histrackmap.model.geometry import inverse_sigmoid

    for value, lowest in ((0.0, 0.0), (0.01, 9e-3)):
        logit = inverse_sigmoid(torch.tensor(value)).requires_grad_(True)
        logit.sigmoid().backward()
        assert logit.grad >= lowest and (value > 0 or logit.grad < 2e-4)
