"""Training: clip sampling, the loss falls on a fixed sample, stage freezing, the CLI with resume."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from histrackmap.model.checkpoint import load_checkpoint, sidecar_path, training_state_path
from histrackmap.model.config import ModelConfig
from histrackmap.model.model import HisTrackMap
from histrackmap.model.train import (
    TrainConfig, TrainingScene, apply_stage, build_optimizer, clip_examples, clip_loss, data_fingerprint,
    find_scene_folders, main, sample_clip, train_step,
)


def test_clips_are_5_sorted_frames_within_a_span_of_10() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        clip = sample_clip(40, rng, 5, 10)
        assert len(clip) == 5 and clip == sorted(set(clip)) and clip[-1] - clip[0] < 10
        assert 0 <= clip[0] and clip[-1] < 40
    assert sample_clip(3, rng, 5, 10) == [0, 1, 2]
    assert sample_clip(1, rng, 5, 10) == [0]


def test_a_few_steps_on_a_fixed_clip_reduce_the_loss(tiny_scene, config: ModelConfig) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config)
    scene = TrainingScene.load(tiny_scene.extracted / "tiny-0001")
    clip = clip_examples(scene, [0, 2, 3], tiny_scene.dataroot, config)
    assert [len(targets) for _, targets in clip] == [4, 4, 4]
    train_config = TrainConfig(steps=5)
    loss_config = apply_stage(model, 3, train_config.loss)
    optimizer = build_optimizer(model, train_config)
    losses = [train_step(model, optimizer, clip, loss_config, 35.0)["total"] for _ in range(5)]
    with torch.no_grad():
        losses.append(float(clip_loss(model, clip, loss_config)[0]))
    assert all(later < earlier for earlier, later in zip(losses, losses[1:])), losses
    assert optimizer.param_groups[0]["lr"] == 5e-5 and optimizer.param_groups[1]["lr"] == 5e-4  # backbone x 0.1


def test_stage_1_trains_the_bev_only(tiny_scene, config: ModelConfig) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config)
    scene = TrainingScene.load(tiny_scene.extracted / "tiny-0001")
    clip = clip_examples(scene, [0, 1], tiny_scene.dataroot, config)
    train_config = TrainConfig(stage=1, steps=1)
    loss_config = apply_stage(model, 1, train_config.loss)
    decoder_before = [p.clone() for p in model.decoder.parameters()]
    backbone_before = [p.clone() for p in model.backbone.parameters()]
    parts = train_step(model, build_optimizer(model, train_config), clip, loss_config, 35.0)
    assert set(parts) == {"seg_focal", "seg_dice", "total"}
    assert all(torch.equal(a, b) for a, b in zip(decoder_before, model.decoder.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(backbone_before, model.backbone.parameters()))
    apply_stage(model, 3, train_config.loss)
    assert model.config.use_bev_prior and not model.config.use_pv_prior  # stage 3: BEV prior only


def test_cli_trains_saves_and_resumes(tiny_scene, tmp_path: Path, config: ModelConfig) -> None:
    out = tmp_path / "ckpt" / "model.safetensors"
    common = ["--extracted", str(tiny_scene.extracted), "--dataroot", str(tiny_scene.dataroot), "--out", str(out)]
    assert main(common + ["--steps", "2", "--save-every", "1"]) == 0
    sidecar = json.loads(sidecar_path(out).read_text())
    assert sidecar["step"] == 2 and sidecar["config"]["name"] == "tiny"
    assert sidecar["training_data_fingerprint"] == data_fingerprint(find_scene_folders(tiny_scene.extracted))
    assert training_state_path(out).is_file()
    assert main(common + ["--steps", "3", "--resume"]) == 0
    model, info = load_checkpoint(out)
    assert info.step == 3 and info.extra["stage"] == 3
    assert model.config == ModelConfig.from_dict(json.loads(sidecar_path(out).read_text())["config"])
    assert model.config.use_bev_prior and not model.config.use_pv_prior  # stage 3 is recorded


def test_cli_help() -> None:
    result = subprocess.run([sys.executable, "-m", "histrackmap.model.train", "--help"], capture_output=True, text=True,
                            check=True)
    assert "--extracted" in result.stdout and "--resume" in result.stdout
