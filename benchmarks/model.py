"""Speed and memory of the HisTrackMap network, per camera rig: inference FPS over a whole scene,
training time and peak GPU memory per clip.

    .venv/bin/python benchmarks/model.py [--device cpu|cuda] [--config tiny|paper] [--rigs nuscenes av2]
                                         [--precisions fp32 bf16] [--frames N] [--train-steps N]
                                         [--budget-s S] [--threads N] [--json FILE]

Defaults: on CPU the tiny config in fp32 (what runs on 2 cores); on CUDA the paper config (ResNet-50,
nuScenes 6 cameras at 480x800, AV2 7 cameras at 608x608) in fp32 and bf16. Random images on an
evenly spread camera ring. For each rig and precision:

- `inference`: `model(...)` frame by frame over a whole scene of `--frames` frames (a nuScenes scene
  has ~40 keyframes) with its track state (the paper's thresholds), after 3 warm-up frames: frames /
  wall time, everything but image decoding (the history maps are updated on the CPU every frame);
  on a CPU also frames / this thread's CPU time (what one core gives when others load the machine).
  Paper: HisTrackMap 10.3 FPS, MapTracker 10.9 FPS on an A100. And `tracked`: the steady state with
  20 live track queries (history maps, prior fusion and track propagation every frame);
- on a CPU in fp32: the FLOPs of one tracked frame (torch's FlopCounterMode) and one thread's fp32
  matmul peak, and the fraction of that peak the tracked frame rate reaches;
- `training`: one optimiser step on one 5-frame clip (every frame forward + backward, AdamW, stage 3,
  4 GT lines per frame), median over `--train-steps` after one warm-up step: seconds per clip, and
  on a GPU the step's peak allocated memory.

Each figure is printed (and flushed) as soon as it is measured, so a run that is cut off still shows
every figure it got; a new measurement starts only while `--budget-s` is not spent (a GPU check
must end within 5 minutes). `--json FILE` keeps the figures so far after each one.
"""

from __future__ import annotations

import argparse
import signal
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from histrackmap.fileio import atomic_write_json
from histrackmap.geometry.se3 import inverse_se3, se2_matrix
from histrackmap.model.backbone import count_parameters
from histrackmap.model.config import ModelConfig
from histrackmap.training.data import ClipFrame
from histrackmap.model.devices import resolve_device
from histrackmap.model.inputs import FrameImages
from histrackmap.model.model import FrameInputs, HisTrackMap, Selection, TrackState
from histrackmap.training.parallel import FrameRunner
from histrackmap.training.schedule import TrainConfig, apply_stage, build_optimizer
from histrackmap.training.targets import build_targets
from histrackmap.training.training import train_step

CAMERAS = {"nuscenes": 6, "av2": 7}
WARMUP_FRAMES = 3
LIVE_TRACKS = 20
PAPER_FPS = "paper: HisTrackMap 10.3 FPS, MapTracker 10.9 FPS (A100)"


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


def _autocast(device: torch.device, precision: str) -> torch.autocast:
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def scene_fps(model: HisTrackMap, cameras: torch.Tensor, frames: int, device: torch.device, precision: str, *,
              live_tracks: int = 0, cpu_time: list[float] | None = None) -> float:
    """Frames per second over `frames` frames with the network's own track state (`model(...)`), or with
    `live_tracks` track queries kept alive every frame when > 0. `cpu_time`: gets the frames per second
    of this thread's CPU time appended (on a shared machine the wall time counts the other processes')."""
    config = model.config
    tracks = min(live_tracks, config.num_queries)
    motion = np.linalg.inv(se2_matrix(0.01, 1.5, 0.0))
    images = torch.randn(cameras.shape[0], 3, config.image_height, config.image_width, device=device)
    cameras = cameras.to(device)
    state = TrackState.empty(config, device=device)
    start = time.perf_counter()
    start_cpu = time.thread_time()
    with torch.inference_mode(), _autocast(device, precision):
        for frame in range(WARMUP_FRAMES + frames):
            if frame == WARMUP_FRAMES:
                _sync(device)
                start = time.perf_counter()
                start_cpu = time.thread_time()
            inputs = FrameInputs(images, cameras, motion)
            if not tracks:
                _, state, _ = model(inputs, state)
                continue
            output = model.run_frame(inputs, state)
            keep_detection = np.zeros(config.num_queries, dtype=bool)
            if len(state) == 0:
                keep_detection[:tracks] = True
            state, _ = model.next_state(output, Selection(keep_detection, np.ones(len(state), dtype=bool)))
        _sync(device)
    if cpu_time is not None:
        cpu_time.append(frames / max(time.thread_time() - start_cpu, 1e-9))
    return frames / (time.perf_counter() - start)


def frame_flops(model: HisTrackMap, cameras: torch.Tensor, device: torch.device, live_tracks: int) -> int:
    """Floating-point operations of one frame with `live_tracks` live tracks (torch's FlopCounterMode:
    matmuls and convolutions, 2 per multiply-add; grid sampling, norms and the rest uncounted)."""
    from torch.utils.flop_counter import FlopCounterMode

    config = model.config
    motion = np.linalg.inv(se2_matrix(0.01, 1.5, 0.0))
    images = torch.randn(cameras.shape[0], 3, config.image_height, config.image_width, device=device)
    cameras = cameras.to(device)
    state = TrackState.empty(config, device=device)
    with torch.no_grad():
        output = model.run_frame(FrameInputs(images, cameras, motion), state)
        keep = np.zeros(config.num_queries, dtype=bool)
        keep[:min(live_tracks, config.num_queries)] = True
        state, _ = model.next_state(output, Selection(keep, np.ones(0, dtype=bool)))
        counter = FlopCounterMode(display=False)
        with counter:
            model.run_frame(FrameInputs(images, cameras, motion), state)
    return int(counter.get_total_flops())


def matmul_peak_gflops(repeats: int = 5) -> float:
    """One thread's fp32 matmul rate (GFLOP/s), best of sizes 256-1024 and `repeats` tries: the limit a
    CPU figure is compared with (run it with --threads 1)."""
    best = 0.0
    for size in (256, 512, 1024):
        a, b = torch.randn(size, size), torch.randn(size, size)
        a @ b
        for _ in range(repeats):
            start = time.thread_time()
            for _ in range(4):
                a @ b
            best = max(best, 4 * 2 * size**3 / max(time.thread_time() - start, 1e-9) / 1e9)
    return best


def training_step(model: HisTrackMap, cameras: torch.Tensor, steps: int, device: torch.device,
                  precision: str) -> tuple[float, float | None]:
    """(median seconds of a step on one 5-frame clip, peak GPU GiB of those steps or None on CPU)."""
    config = model.config
    lines = [np.array([[-25.0, y], [25.0, y]]) for y in (-6.0, -2.0, 2.0, 6.0)]
    targets = build_targets(config, lines, np.array([1, 2, 1, 2]), np.arange(4))
    rng = np.random.default_rng(0)
    clip = [ClipFrame("bench", k, FrameImages(
        rgb=rng.integers(0, 256, size=(cameras.shape[0], config.image_height, config.image_width, 3), dtype=np.uint8),
        image_SE3_local=cameras.numpy()), targets, se2_matrix(0.0, 1.0 * k, 0.0)) for k in range(5)]
    train_config = TrainConfig.for_stage(3, steps=steps + 1, clips_per_step=1, precision=precision)
    loss_config = apply_stage(model, 3, train_config.loss)
    optimizer = build_optimizer(model, train_config)
    runner = FrameRunner(model, precision=precision)
    timings = []
    for step in range(steps + 1):
        if step == 1 and device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        start = time.perf_counter()
        train_step(model, optimizer, [clip], loss_config, train_config, rng, device=device, runner=runner)
        _sync(device)
        if step >= 1:
            timings.append(time.perf_counter() - start)
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    del optimizer
    model.zero_grad(set_to_none=True)
    return statistics.median(timings), peak


class Report:
    """Figures as they come: printed and flushed at once, kept in `--json`."""

    def __init__(self, target: Path | None, header: dict[str, Any]) -> None:
        self.target, self.figures, self.header = target, [], header

    def add(self, line: str, **figure: Any) -> None:
        print(line, flush=True)
        self.figures.append(figure)
        if self.target is not None:
            atomic_write_json(self.target, {**self.header, "figures": self.figures}, indent=1)


def _cut_off(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default: %(default)s)")
    parser.add_argument("--config", choices=("tiny", "paper"), default=None,
                        help="network size (default: paper on CUDA, tiny on CPU)")
    parser.add_argument("--rigs", nargs="+", choices=tuple(CAMERAS), default=list(CAMERAS))
    parser.add_argument("--precisions", nargs="+", choices=("fp32", "bf16"), default=None,
                        help="default: fp32 bf16 on CUDA, fp32 on CPU")
    parser.add_argument("--frames", type=int, default=None, help="frames of the scene (default: 40 on CUDA, 10 on CPU)")
    parser.add_argument("--train-steps", type=int, default=3, help="timed training steps (0: no training figure)")
    parser.add_argument("--budget-s", type=float, default=240.0,
                        help="start no new measurement after this many seconds (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--json", type=Path, default=None, help="write the figures so far to this file")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, _cut_off)
    started = time.perf_counter()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        device = resolve_device(args.device)
    except ValueError as error:
        print(error, file=sys.stderr)
        return 2
    gpu = device.type == "cuda"
    size = args.config or ("paper" if gpu else "tiny")
    precisions = args.precisions or (["fp32", "bf16"] if gpu else ["fp32"])
    frames = args.frames or (40 if gpu else 10)
    where = torch.cuda.get_device_name(device) if gpu else f"cpu, {torch.get_num_threads()} threads"
    report = Report(args.json, {"device": where, "torch": torch.__version__, "config": size, "frames": frames})
    print(f"device={where} torch={torch.__version__} cuda={torch.version.cuda} config={size} frames={frames} "
          f"budget={args.budget_s:.0f}s; {PAPER_FPS}", flush=True)
    try:
        for precision in precisions:
            for rig in args.rigs:
                if time.perf_counter() - started > args.budget_s:
                    print(f"{rig} {precision}: skipped (budget of {args.budget_s:.0f} s spent)", flush=True)
                    continue
                measure(report, size, rig, precision, device, frames, args.train_steps, started, args.budget_s)
    except KeyboardInterrupt as stop:
        print(f"cut off ({stop}) after {len(report.figures)} figure(s), {time.perf_counter() - started:.0f} s",
              flush=True)
        return 1
    print(f"done: {len(report.figures)} figure(s) in {time.perf_counter() - started:.0f} s", flush=True)
    return 0


def measure(report: Report, size: str, rig: str, precision: str, device: torch.device, frames: int,
            train_steps: int, started: float, budget_s: float) -> None:
    torch.manual_seed(0)
    config = (ModelConfig.paper if size == "paper" else ModelConfig.tiny)(rig=rig)
    model = HisTrackMap(config).to(device).eval()
    cameras = camera_ring(config, CAMERAS[rig])
    tag = f"{config.name} {rig} {CAMERAS[rig]}x{config.image_height}x{config.image_width} {precision}"
    if precision == "fp32":
        report.add(f"{tag}: {count_parameters(model):,} parameters", rig=rig, precision=precision,
                   parameters=count_parameters(model))
    try:
        cpu: list[float] = []
        fps = scene_fps(model, cameras, frames, device, precision, cpu_time=cpu)
        on_cpu = f"; {cpu[0]:.2f} FPS of this thread's CPU time ({1000 / cpu[0]:.0f} ms)" if device.type == "cpu" else ""
        report.add(f"{tag}: inference {fps:.2f} FPS over a {frames}-frame scene ({1000 / fps:.0f} ms/frame){on_cpu}",
                   rig=rig, precision=precision, figure="inference_fps", value=fps, cpu_fps=cpu[0])
        fps = scene_fps(model, cameras, frames, device, precision, live_tracks=LIVE_TRACKS, cpu_time=cpu)
        on_cpu = f"; {cpu[1]:.2f} FPS of CPU time ({1000 / cpu[1]:.0f} ms)" if device.type == "cpu" else ""
        report.add(f"{tag}: tracked {fps:.2f} FPS with {min(LIVE_TRACKS, config.num_queries)} live tracks{on_cpu}",
                   rig=rig, precision=precision, figure="tracked_fps", value=fps, cpu_fps=cpu[1])
        if device.type == "cpu" and precision == "fp32":
            flops = frame_flops(model, cameras, device, LIVE_TRACKS)
            peak = matmul_peak_gflops()
            rate = flops * cpu[1] / 1e9
            report.add(f"{tag}: {flops / 1e6:.0f} MFLOP per frame (matmuls and convolutions, {LIVE_TRACKS} live "
                       f"tracks): {rate:.1f} GFLOP/s at the tracked CPU-time rate, {100 * rate / peak:.0f}% of this "
                       f"core's fp32 matmul peak ({peak:.0f} GFLOP/s, {torch.get_num_threads()} thread(s)); "
                       f"{peak * 1e9 / flops:.0f} FPS at that peak",
                       rig=rig, precision=precision, figure="flops", value=flops, peak_gflops=peak,
                       fraction_of_peak=rate / peak)
        if train_steps > 0 and time.perf_counter() - started < budget_s:
            seconds, peak = training_step(model.train(), cameras, train_steps, device, precision)
            memory = f", peak GPU memory {peak:.2f} GiB" if peak is not None else ""
            report.add(f"{tag}: training {seconds:.3f} s per 5-frame clip (forward + backward + AdamW){memory}",
                       rig=rig, precision=precision, figure="train_s_per_clip", value=seconds, peak_gib=peak)
    except torch.cuda.OutOfMemoryError as error:
        report.add(f"{tag}: out of GPU memory ({str(error).splitlines()[0]})", rig=rig, precision=precision,
                   figure="oom")
    finally:
        del model
        if device.type == "cuda":
            torch.cuda.empty_cache()


if __name__ == "__main__":
    sys.exit(main())
