"""The `histrackmap` predictor: the network run frame by frame over one scene, with its history maps.

`predict_scene(frames, dataroot, checkpoint)` returns the scene's `predictions` table
(data_specs.predictions): per frame, one row per decoded query (the `N_q` detection queries, then
the track queries the frame started with), with its class (argmax of the logits), score `S` and
its `N_p` points in the frame's local coordinates (metres), as MapTracker's
`post_process(thr=0.0)` writes every query so that mAP ranks all of them. The queries the network
keeps as tracks (detection queries with `S >= tau_det` start one, track queries with
`S >= tau_track` continue theirs) carry their track id; the others have a null `track_id`, so
C-mAP and the merge see the network's own tracks only and the `predict` stage needs no tracker.

The checkpoint is loaded once per process — once per Dask worker, however many scenes it predicts:
a module-level cache keyed by the resolved path, its modification time and the device
(`load_counts` tells how often each checkpoint was read here). `devices.resolve_device("auto")` is
the process's GPU when it has one (`cuda`, which a worker's `CUDA_VISIBLE_DEVICES` narrows), else the CPU.
`NetworkPredictor` is this predictor behind the `predict` stage's one interface
(`histrackmap.predictors.base.Predictor`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from data_specs import frames as frames_spec
from histrackmap.model.checkpoint import CheckpointInfo, load_checkpoint
from histrackmap.model.devices import resolve_device
from histrackmap.model.geometry import denormalize_points
from histrackmap.geometry.se3 import planar_pose_noise as pose_noise
from histrackmap.model.inputs import FrameImages, SceneFrame, ego_motion, inputs_from_images, load_frame_images, scene_frames
from histrackmap.model.model import EncodedFrame, HisTrackMap, TrackState
from histrackmap.predictors.base import PredictorError, SceneInputs, ScenePredictions, scene_of
from histrackmap.predictors.tables import predictions_table
from histrackmap.tracking.scene import scene_seed
from histrackmap.types import Roi

log = logging.getLogger(__name__)

_CACHE: dict[tuple[str, int, str], tuple[HisTrackMap, CheckpointInfo]] = {}
_CACHE_LOCK = threading.Lock()
_CACHE_SIZE = 2
_LOADS: dict[str, int] = {}  # resolved checkpoint path -> times read from disk in this process
def cached_model(checkpoint: Path, device: str | torch.device = "cpu") -> tuple[HisTrackMap, CheckpointInfo]:
    """The checkpoint's network, loaded once per (path, mtime, device) in this process."""
    path = Path(checkpoint).expanduser().resolve()
    key = (str(path), path.stat().st_mtime_ns if path.exists() else -1, str(device))
    with _CACHE_LOCK:
        if key not in _CACHE:
            if len(_CACHE) >= _CACHE_SIZE:
                _CACHE.pop(next(iter(_CACHE)))
            log.info("loading HisTrackMap checkpoint %s on %s", path, device)
            _CACHE[key] = load_checkpoint(path, device=device)
            _LOADS[str(path)] = _LOADS.get(str(path), 0) + 1
        return _CACHE[key]


def load_counts() -> dict[str, int]:
    """How many times each checkpoint (resolved path) was read from disk in this process."""
    with _CACHE_LOCK:
        return dict(_LOADS)


def clear_cache() -> None:
    with _CACHE_LOCK:
        _CACHE.clear()


def predict_scene(frames: pa.Table, dataroot: Path, checkpoint: Path, *, device: str | torch.device = "cpu",
                  roi: Roi | None = None, pose_noise_t_m: float = 0.0, pose_noise_r_rad: float = 0.0,
                  seed: int = 0) -> pa.Table:
    """Every decoded query of the one scene in `frames` (images read under `dataroot`), tracks marked.

    `device`: "cpu", "cuda[:N]" or "auto" (`resolve_device`).
    `roi`: the run's ROI; a checkpoint trained for another one is refused (ValueError).
    `pose_noise_*`: the paper's robustness study, Gaussian noise on the motion that warps the history
    maps (seeded by `seed` and the scene id); 0 is exact.
    """
    device = resolve_device(device)
    model, _ = cached_model(checkpoint, device)
    if roi is not None and roi != model.config.roi:
        raise ValueError(f"{checkpoint}: the model predicts a {model.config.roi.name} ROI, the run uses {roi.name}")
    return run_scene(model, frames, dataroot, device=device, pose_noise_t_m=pose_noise_t_m,
                     pose_noise_r_rad=pose_noise_r_rad, seed=seed)


@dataclass(frozen=True)
class NetworkPredictor:
    """The `predict` stage's `Predictor` running the network of `checkpoint` over each scene.

    `roi`: the run's ROI (a checkpoint trained for another one is refused); `device`: "cpu",
    "cuda[:N]" or "auto" (its notes say where it ran); `threads`: torch's threads for it (a Dask
    worker's own, not every core of the machine; None: as the process has them).
    """

    checkpoint: Path
    roi: Roi | None = None
    device: str = "cpu"
    threads: int | None = None
    name: str = field(default="histrackmap", init=False)
    needs_gt: bool = field(default=False, init=False)

    def predict_scene(self, scene: SceneInputs) -> ScenePredictions:
        if scene.dataroot is None:
            raise PredictorError(f"the histrackmap predictor needs the dataset root of the camera images "
                                 f"(scene {scene_of(scene.frames)[1]})")
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        device = resolve_device(self.device)
        table = predict_scene(scene.frames, scene.dataroot, self.checkpoint, roi=self.roi, device=device)
        return ScenePredictions(table, {"device": str(device)})


def run_scene(model: HisTrackMap, frames: pa.Table, dataroot: Path, *, device: str | torch.device = "cpu",
              pose_noise_t_m: float = 0.0, pose_noise_r_rad: float = 0.0, seed: int = 0,
              images: Callable[[SceneFrame], FrameImages] | None = None,
              features: Callable[[SceneFrame], EncodedFrame] | None = None) -> pa.Table:
    """The network over one scene, frame by frame with its track state: the `predictions` table.

    `images`: where a frame's decoded cameras come from (default: read under `dataroot`), e.g. a
    training cache for validation. `features`: each frame's encoder output computed beforehand
    (a frozen encoder's cache or an oracle BEV: the ceilings of `benchmarks/ceilings.py`).
    """
    frames = frames_spec.validate(frames)
    dataset, scene_id = scene_of(frames)
    config = model.config
    rng = np.random.default_rng(scene_seed(seed, scene_id))
    noisy = pose_noise_t_m > 0.0 or pose_noise_r_rad > 0.0
    torch_device = torch.device(device)
    state = TrackState.empty(config, device=torch_device)
    frame_column: list[np.ndarray] = []
    class_column: list[np.ndarray] = []
    score_column: list[np.ndarray] = []
    track_column: list[np.ndarray] = []
    polylines: list[np.ndarray] = []
    previous = None
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for frame in scene_frames(frames):
                noise = pose_noise(rng, pose_noise_t_m, pose_noise_r_rad) if noisy and previous is not None else None
                decoded = images(frame) if images is not None else load_frame_images(frame, Path(dataroot), config)
                inputs = inputs_from_images(decoded, ego_motion(frame, previous), device=torch_device,
                                            history_noise=noise, features=features(frame) if features else None)
                output, state, chosen = model(inputs, state)
                previous = frame.local2global
                last = output.decoder
                count = last.points.shape[1]
                points = denormalize_points(last.points[-1], config.roi).cpu().numpy().astype(np.float64)
                track_ids = np.full(count, -1, dtype=np.int64)
                track_ids[chosen] = state.track_ids
                frame_column.append(np.full(count, frame.frame_index, dtype=np.int32))
                class_column.append(last.logits[-1].argmax(-1).cpu().numpy().astype(np.int8))
                score_column.append(output.output_scores)
                track_column.append(track_ids)
                polylines.extend(points)
    finally:
        model.train(was_training)

    def joined(parts: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype)

    track_ids = joined(track_column, np.int64)
    track_list = pa.array(track_ids, type=pa.int64(), mask=track_ids < 0)
    return predictions_table(dataset, scene_id, joined(frame_column, np.int32), joined(class_column, np.int8),
                             joined(score_column, np.float32), polylines, track_list)
