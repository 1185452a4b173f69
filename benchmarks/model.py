"""Speed of the HisTrackMap network on this machine (CPU unless --device says otherwise).

    .venv/bin/python benchmarks/model.py [--config tiny|paper] [--cameras 6] [--frames 20] [--tracks 20]
                                         [--train-steps 3] [--threads N] [--device cpu]

Prints the parameter count, inference ms per frame in steady state (with `--tracks` live track
queries carrying history maps, so the prior fusion and the history-map update run every frame), the
plain `model(...)` path, and training ms per frame (clips of 5 frames, forward + backward + AdamW).
Random images and an evenly spread camera ring; the figures are the medians over frames.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from histrackmap.geometry.se3 import inverse_se3, se2_matrix
from histrackmap.model.backbone import count_parameters
from histrackmap.model.config import ModelConfig
from histrackmap.model.data import ClipFrame
from histrackmap.model.inputs import FrameImages
from histrackmap.model.model import FrameInputs, HisTrackMap, Selection, TrackState
from histrackmap.model.targets import build_targets
from histrackmap.model.schedule import TrainConfig, apply_stage, build_optimizer
from histrackmap.model.training import train_step


def camera_ring(config: ModelConfig, count: int) -> torch.Tensor:
    """(count, 4, 4) local -> image of horizontal cameras spread in yaw, 1.5 m up, ~90 degree FOV."""
    matrices = []
    for k in range(count):
        yaw = 2.0 * np.pi * k / count
        c, s = np.cos(yaw), np.sin(yaw)
        cam2ego = np.eye(4)
        cam2ego[:3, :3] = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        cam2ego[:3, 3] = [0.0, 0.0, 1.5]
        K = np.eye(4)
        K[:3, :3] = [[config.image_width / 2, 0, config.image_width / 2],
                     [0, config.image_width / 2, config.image_height / 2], [0, 0, 1]]
        matrices.append(K @ inverse_se3(cam2ego))
    return torch.tensor(np.stack(matrices), dtype=torch.float32)


def bench_inference(model: HisTrackMap, cameras: torch.Tensor, frames: int, tracks: int,
                    device: torch.device) -> tuple[float, float]:
    """(median ms / frame with `tracks` live tracks, median ms / frame of `model(...)`)."""
    config = model.config
    motion = np.linalg.inv(se2_matrix(0.01, 1.5, 0.0))
    images = torch.randn(cameras.shape[0], 3, config.image_height, config.image_width, device=device)
    state = TrackState.empty(config, device=device)
    with_tracks, plain = [], []
    with torch.inference_mode():
        for frame in range(frames + 2):
            inputs = FrameInputs(images, cameras.to(device), motion)
            start = time.perf_counter()
            output = model.run_frame(inputs, state)
            keep_detection = np.zeros(config.num_queries, dtype=bool)
            if len(state) == 0:
                keep_detection[:tracks] = True
            state, _ = model.next_state(output, Selection(keep_detection, np.ones(len(state), dtype=bool)))
            _sync(device)
            if frame >= 2:  # warm-up frames excluded
                with_tracks.append(time.perf_counter() - start)
        plain_state = TrackState.empty(config, device=device)
        for frame in range(frames + 2):
            start = time.perf_counter()
            _, plain_state, _ = model(FrameInputs(images, cameras.to(device), motion), plain_state)
            _sync(device)
            if frame >= 2:
                plain.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(with_tracks), 1000.0 * statistics.median(plain)


def bench_training(model: HisTrackMap, cameras: torch.Tensor, steps: int, device: torch.device) -> float:
    """Median ms per frame of a training step on one 5-frame clip (4 GT lines per frame)."""
    config = model.config
    lines = [np.array([[-25.0, y], [25.0, y]]) for y in (-6.0, -2.0, 2.0, 6.0)]
    targets = build_targets(config, lines, np.array([1, 2, 1, 2]), np.arange(4))
    rng = np.random.default_rng(0)
    clip = [ClipFrame("bench", k, FrameImages(
        rgb=rng.integers(0, 256, size=(cameras.shape[0], config.image_height, config.image_width, 3), dtype=np.uint8),
        image_SE3_local=cameras.numpy()), targets, se2_matrix(0.0, 1.0 * k, 0.0)) for k in range(5)]
    train_config = TrainConfig.for_stage(3, steps=steps, clips_per_step=1)
    loss_config = apply_stage(model, 3, train_config.loss)
    optimizer = build_optimizer(model, train_config)
    timings = []
    for step in range(steps + 1):
        start = time.perf_counter()
        train_step(model, optimizer, [clip], loss_config, train_config, rng, device=device)
        _sync(device)
        if step >= 1:
            timings.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(timings) / len(clip)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=("tiny", "paper"), default="tiny")
    parser.add_argument("--cameras", type=int, default=6, help="cameras per frame (nuScenes 6, AV2 7)")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--tracks", type=int, default=20, help="live track queries in the steady state")
    parser.add_argument("--train-steps", type=int, default=3, help="0 skips the training figure")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    config = ModelConfig.tiny() if args.config == "tiny" else ModelConfig.paper()
    model = HisTrackMap(config).to(device).eval()
    cameras = camera_ring(config, args.cameras)
    print(f"config={config.name} device={device} threads={torch.get_num_threads()} cameras={args.cameras} "
          f"images={config.image_height}x{config.image_width} bev={config.bev_shape[0]}x{config.bev_shape[1]} "
          f"queries={config.num_queries}")
    print(f"parameters: {count_parameters(model):,} (backbone {count_parameters(model.backbone):,}, "
          f"BEV encoder {count_parameters(model.bev_encoder):,}, decoder {count_parameters(model.decoder):,}, "
          f"prior fusion {count_parameters(model.prior_fusion):,})")
    tracked, plain = bench_inference(model, cameras, args.frames, min(args.tracks, config.num_queries), device)
    print(f"inference: {tracked:.1f} ms/frame with {min(args.tracks, config.num_queries)} live tracks "
          f"({1000.0 / tracked:.1f} FPS); model(...) with the paper's thresholds: {plain:.1f} ms/frame")
    if args.train_steps > 0:
        print(f"training: {bench_training(model, cameras, args.train_steps, device):.1f} ms/frame "
              "(5-frame clips, forward + backward + AdamW)")


if __name__ == "__main__":
    main()
