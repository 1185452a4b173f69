"""Training: clip sampling, the loss falls, stage freezing, backbone gradients, pose noise, the CLI."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from histrackmap.model.checkpoint import load_checkpoint, sidecar_path, training_state_path
from histrackmap.model.config import ModelConfig
from histrackmap.training.data import clip_from
from histrackmap.model.geometry import transform_normalized_points, warp_bev
from histrackmap.model.inputs import inputs_from_images
from histrackmap.model.model import HisTrackMap, TrackState
from histrackmap.training.schedule import TrainConfig, apply_stage, build_optimizer, lr_factor
from histrackmap.training.train import main
from histrackmap.training.training import clip_backward, train_step

from histrackmap.geometry.se3 import se2_matrix


def test_clips_are_5_sorted_frames_within_a_span_of_10() -> None:
    rng = np.random.default_rng(0)
    for start in range(36):
        clip = clip_from(start, 40, rng, 5, 10)
        assert len(clip) == 5 and clip == sorted(set(clip)) and clip[0] == start and clip[-1] - clip[0] < 10
        assert clip[-1] < 40
    assert clip_from(0, 3, rng, 5, 10) == [0, 1, 2]
    assert clip_from(37, 40, rng, 5, 10) == [37, 38, 39]  # the window is cut at the scene's end
    assert clip_from(0, 1, rng, 5, 10) == [0]


def test_stage_schedules_follow_maptracker() -> None:
    for stage, floor, clips, grad in ((1, 5e-2, 1, "first_last"), (2, 0.95, 6, "last"), (3, 3e-3, 2, "last")):
        config = TrainConfig.for_stage(stage, steps=1000)
        assert (config.min_lr_ratio, config.clips_per_step, config.backbone_grad_frames) == (floor, clips, grad)
    config = TrainConfig.for_stage(3, steps=1000)  # warm-up 100 steps (a tenth of the run), cosine over all
    assert lr_factor(0, config) == pytest.approx(1.0 / 3.0)
    assert lr_factor(50, config) == pytest.approx((1 - 2 / 3 * 0.5) * (3e-3 + (1 - 3e-3) * 0.5 * (1 + np.cos(np.pi * 0.05))))
    assert lr_factor(500, config) == pytest.approx(3e-3 + (1 - 3e-3) * 0.5)
    assert lr_factor(1000, config) == pytest.approx(3e-3)
    assert [config.backbone_grad(p, 5) for p in range(5)] == [False, False, False, False, True]
    stage1 = TrainConfig.for_stage(1)
    assert [stage1.backbone_grad(p, 5) for p in range(5)] == [True, False, False, False, True]


def test_parameter_groups_and_learning_rates(config: ModelConfig) -> None:
    model = HisTrackMap(config)
    stage3 = build_optimizer(model, TrainConfig.for_stage(3))
    assert {g["name"]: g["lr"] for g in stage3.param_groups} == {"backbone": 5e-4, "bev": 2.5e-4, "heads": 5e-4}
    pretrained = build_optimizer(model, TrainConfig.for_stage(2, backbone_lr_mult=0.1))
    assert {g["name"]: g["lr"] for g in pretrained.param_groups} == {"backbone": 5e-5, "bev": 5e-4, "heads": 5e-4}
    registered = sum(len(g["params"]) for g in stage3.param_groups)
    assert registered == len(list(model.parameters()))


def test_a_few_steps_on_a_fixed_clip_reduce_the_loss(config: ModelConfig, frame_cache) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config)
    clip = frame_cache.clip(0, [0, 2, 3])
    assert [len(frame.targets) for frame in clip] == [4, 4, 4]
    train_config = TrainConfig.for_stage(3, steps=5, pose_noise_t_m=0.0, pose_noise_r_rad=0.0)
    loss_config = apply_stage(model, 3, train_config.loss)
    optimizer = build_optimizer(model, train_config)
    rng = np.random.default_rng(0)
    losses = [train_step(model, optimizer, [clip], loss_config, train_config, rng)["total"] for _ in range(6)]
    assert all(later < earlier for earlier, later in zip(losses, losses[1:])), losses


def test_stage_1_trains_the_bev_only(config: ModelConfig, frame_cache) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config)
    clip = frame_cache.clip(0, [0, 1])
    train_config = TrainConfig.for_stage(1, steps=1)
    loss_config = apply_stage(model, 1, train_config.loss)
    decoder_before = [p.clone() for p in model.decoder.parameters()]
    backbone_before = [p.clone() for p in model.backbone.parameters()]
    parts = train_step(model, build_optimizer(model, train_config), [clip], loss_config, train_config,
                       np.random.default_rng(0))
    assert set(parts) == {"seg_focal", "seg_dice", "total", "grad_norm"}
    assert all(torch.equal(a, b) for a, b in zip(decoder_before, model.decoder.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(backbone_before, model.backbone.parameters()))
    apply_stage(model, 3, train_config.loss)
    assert model.config.use_bev_prior and not model.config.use_pv_prior  # stage 3: BEV prior only


def test_the_backbone_learns_from_the_last_frame_only(config: ModelConfig, frame_cache) -> None:
    """Backbone gradients of a 3-frame clip with 'last' equal those of its last frame alone (the frames
    are independent graphs: tracks and BEV memory are detached), while the heads see all 3 frames."""
    torch.manual_seed(0)
    model = HisTrackMap(config)
    clip = frame_cache.clip(0, [0, 1, 2])
    calls: list[bool] = []
    model.backbone.register_forward_hook(lambda module, args, out: calls.append(out[0].requires_grad))
    config_last = TrainConfig.for_stage(3, pose_noise_t_m=0.0, pose_noise_r_rad=0.0)
    loss_config = apply_stage(model, 3, config_last.loss)
    clip_backward(model, clip, loss_config, config_last, np.random.default_rng(0))
    assert calls == [False, False, True]
    grads = {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}
    model.zero_grad(set_to_none=True)
    config_all = TrainConfig.for_stage(3, backbone_grad_frames="all", pose_noise_t_m=0.0, pose_noise_r_rad=0.0)
    clip_backward(model, clip, loss_config, config_all, np.random.default_rng(0))
    backbone = [name for name, _ in model.backbone.named_parameters()]
    moved = [name for name in backbone if not torch.allclose(grads["backbone." + name], model.get_parameter(
        "backbone." + name).grad, atol=1e-9)]
    assert moved, "all frames' backbone gradients must differ from the last frame's alone"
    head = "decoder.class_heads.0.weight"
    assert torch.allclose(grads[head], model.get_parameter(head).grad, atol=1e-6)  # heads: same frames either way


def test_frozen_backbone_frames_give_zero_backbone_gradient(config: ModelConfig, frame_cache) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config).train()
    frame = frame_cache.frame(0, 0)
    inputs = inputs_from_images(frame.images, np.eye(4))
    output = model.run_frame(inputs, TrackState.empty(config), backbone_grad=False)
    (output.decoder.logits.sum() + output.seg_logits.sum()).backward()
    assert all(p.grad is None for p in model.backbone.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.bev_encoder.parameters())


def test_pose_noise_moves_the_tracks_but_not_the_bev_memory(config: ModelConfig, frame_cache) -> None:
    """With a 2 m / 0.1 rad perturbation, the decoder's track reference points are the previous points
    moved by the noisy motion; the BEV memory is warped by the true one."""
    torch.manual_seed(0)
    model = HisTrackMap(config).eval()
    frame = frame_cache.frame(0, 1)
    points = torch.tensor([[[0.5, 0.5]] * config.num_points, [[0.3, 0.6]] * config.num_points])
    bev = torch.randn(config.bev_channels, *config.bev_shape)
    state = TrackState.empty(config)
    state = TrackState(track_ids=np.array([0, 1]), class_ids=torch.tensor([1, 2]),
                       queries=torch.randn(2, config.decoder_channels), points=points,
                       history=np.zeros((2, *config.bev_shape), dtype=np.float32), bev=bev, next_id=2)
    motion, noise = se2_matrix(0.0, 2.5, 0.0), se2_matrix(0.1, 2.0, -1.0)
    inputs = inputs_from_images(frame.images, motion, track_noise=noise, history_noise=noise)
    seen: dict[str, torch.Tensor] = {}
    model.decoder.register_forward_pre_hook(lambda module, args: seen.update(refs=args[2]))
    model.bev_encoder.register_forward_pre_hook(lambda module, args: seen.update(memory=args[3]))
    with torch.no_grad():
        model.run_frame(inputs, state)
    expected = transform_normalized_points(points, motion @ noise, config.roi).clamp(0, 1)
    assert torch.allclose(seen["refs"], expected, atol=1e-6)
    assert not torch.allclose(seen["refs"], transform_normalized_points(points, motion, config.roi), atol=1e-3)
    memory, _ = warp_bev(bev, motion, config.roi)
    assert torch.allclose(seen["memory"], memory, atol=1e-6)


def test_cli_trains_saves_resumes_and_refuses_another_stage(tiny_scene, tmp_path: Path) -> None:
    out = tmp_path / "ckpt" / "model.safetensors"
    common = ["--extracted", str(tiny_scene.extracted), "--dataroot", str(tiny_scene.dataroot), "--out", str(out),
              "--clips-per-step", "1"]
    assert main(common + ["--steps", "2", "--save-every", "1"]) == 0
    sidecar = json.loads(sidecar_path(out).read_text())
    assert sidecar["step"] == 2 and sidecar["config"]["name"] == "tiny"
    # the training data's fingerprint: sha256 over "<scene>:<frames sha256>:<gt sha256>" lines
    scene = tiny_scene.extracted / "tiny-0001"
    line = ":".join(["tiny-0001"] + [hashlib.sha256((scene / name).read_bytes()).hexdigest()
                                     for name in ("frames.parquet", "gt_instances.parquet")])
    assert sidecar["training_data_fingerprint"] == hashlib.sha256(f"{line}\n".encode()).hexdigest()
    assert sidecar["extra"]["train_config"]["clips_per_step"] == 1
    assert training_state_path(out).is_file()
    assert main(common + ["--steps", "2", "--resume"]) == 0  # already done: nothing to do, same config
    assert main(common + ["--steps", "2", "--resume", "--stage", "2"]) == 2  # another stage: refused
    model, info = load_checkpoint(out)
    assert info.step == 2 and info.extra["stage"] == 3
    assert model.config == ModelConfig.from_dict(json.loads(sidecar_path(out).read_text())["config"])
    assert model.config.use_bev_prior and not model.config.use_pv_prior  # stage 3 is recorded


def test_cli_help() -> None:
    result = subprocess.run([sys.executable, "-m", "histrackmap.training.train", "--help"], capture_output=True, text=True,
                            check=True)
    assert "--extracted" in result.stdout and "--resume" in result.stdout and "--val-extracted" in result.stdout


def test_overfitting_one_clip_recovers_its_ground_truth(tiny_scene, config: ModelConfig, frame_cache) -> None:
    """One 3-frame clip, 200 steps at a constant 2e-3: the loss falls more than 10x, and the network's
    own decoding (every query, its tracks) then scores mAP = 1 on the clip's frames. (At 120 steps it
    held with 1 torch thread only: 2 threads' reductions reached 0.89; 200 steps hold with 1, 2 and 3.)"""
    import pyarrow as pa
    import pyarrow.compute as pc

    from histrackmap.metrics import MetricsConfig, evaluate_scene
    from histrackmap.model.predictor import run_scene

    torch.manual_seed(0)
    model = HisTrackMap(config)
    positions = [0, 1, 2]
    clip = frame_cache.clip(0, positions)
    train_config = TrainConfig.for_stage(3, steps=200, lr=2e-3, min_lr_ratio=1.0, warmup_steps=0,
                                         backbone_grad_frames="all", pose_noise_t_m=0.0, pose_noise_r_rad=0.0)
    loss_config = apply_stage(model, 3, train_config.loss)
    optimizer = build_optimizer(model, train_config)
    rng = np.random.default_rng(0)
    losses = [train_step(model, optimizer, [clip], loss_config, train_config, rng)["total"]
              for _ in range(train_config.steps)]
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])
    members = pa.array(positions, pa.int32())
    frames = tiny_scene.frames.filter(pc.is_in(tiny_scene.frames.column("frame_index"), value_set=members))
    gt = tiny_scene.gt.filter(pc.is_in(tiny_scene.gt.column("frame_index"), value_set=members))
    predictions = run_scene(model, frames, tiny_scene.dataroot)
    assert predictions.num_rows >= len(positions) * config.num_queries  # every query, plus the track queries
    result = evaluate_scene(frames, gt, predictions, None, MetricsConfig(metrics=("map",)))
    assert result.records["map"].mean_ap() == 1.0
    assert predictions.column("track_id").null_count < predictions.num_rows  # it kept tracks
