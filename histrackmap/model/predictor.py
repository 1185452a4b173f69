"""The `histrackmap` predictor: the network run frame by frame over one scene, with its history maps.

`predict_scene(frames, dataroot, checkpoint)` returns the scene's `predictions` table
(data_specs.predictions): per frame, one row per track the network keeps or starts there (detection
queries with `S >= tau_det`, track queries with `S >= tau_track`), with the track id of its track
query, its class (argmax of the logits), score `S` and its `N_p` points in the frame's local
coordinates (metres). Discarded queries are not emitted, so every row has a track id and the
`predict` stage needs no tracker pass.

The checkpoint is loaded once per process (per worker): a module-level cache keyed by the resolved
path, its modification time and the device.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from data_specs import frames as frames_spec
from histrackmap.model.checkpoint import CheckpointInfo, load_checkpoint
from histrackmap.model.geometry import denormalize_points
from histrackmap.geometry.se3 import planar_pose_noise as pose_noise
from histrackmap.model.inputs import frame_inputs, scene_frames
from histrackmap.model.model import HisTrackMap, TrackState
from histrackmap.predictors.base import scene_of
from histrackmap.predictors.tables import predictions_table
from histrackmap.tracking.scene import scene_seed
from histrackmap.types import Roi

log = logging.getLogger(__name__)

_CACHE: dict[tuple[str, int, str], tuple[HisTrackMap, CheckpointInfo]] = {}
_CACHE_LOCK = threading.Lock()
_CACHE_SIZE = 2


def cached_model(checkpoint: Path, device: str | torch.device = "cpu") -> tuple[HisTrackMap, CheckpointInfo]:
    """The checkpoint's network, loaded once per (path, mtime, device) in this process."""
    path = Path(checkpoint).expanduser().resolve()
    key = (str(path), path.stat().st_mtime_ns if path.exists() else -1, str(device))
    with _CACHE_LOCK:
        if key not in _CACHE:
            if len(_CACHE) >= _CACHE_SIZE:
                _CACHE.pop(next(iter(_CACHE)))
            log.info("loading HisTrackMap checkpoint %s", path)
            _CACHE[key] = load_checkpoint(path, device=device)
        return _CACHE[key]


def clear_cache() -> None:
    with _CACHE_LOCK:
        _CACHE.clear()


def predict_scene(frames: pa.Table, dataroot: Path, checkpoint: Path, *, device: str | torch.device = "cpu",
                  roi: Roi | None = None, pose_noise_t_m: float = 0.0, pose_noise_r_rad: float = 0.0,
                  seed: int = 0) -> pa.Table:
    """Predictions with track ids for the one scene in `frames` (images read under `dataroot`).

    `roi`: the run's ROI; a checkpoint trained for another one is refused (ValueError).
    `pose_noise_*`: the paper's robustness study, Gaussian noise on the motion that warps the history
    maps (seeded by `seed` and the scene id); 0 is exact.
    """
    frames = frames_spec.validate(frames)
    dataset, scene_id = scene_of(frames)
    model, _ = cached_model(checkpoint, device)
    config = model.config
    if roi is not None and roi != config.roi:
        raise ValueError(f"{checkpoint}: the model predicts a {config.roi.name} ROI, the run uses {roi.name}")
    rng = np.random.default_rng(scene_seed(seed, scene_id))
    noisy = pose_noise_t_m > 0.0 or pose_noise_r_rad > 0.0
    state = TrackState.empty(config, device=torch.device(device))
    frame_column: list[np.ndarray] = []
    class_column: list[np.ndarray] = []
    score_column: list[np.ndarray] = []
    track_column: list[np.ndarray] = []
    polylines: list[np.ndarray] = []
    previous = None
    with torch.inference_mode():
        for frame in scene_frames(frames):
            noise = pose_noise(rng, pose_noise_t_m, pose_noise_r_rad) if noisy and previous is not None else None
            inputs = frame_inputs(frame, Path(dataroot), config, previous, device=torch.device(device),
                                  history_noise=noise)
            output, state, chosen = model(inputs, state)
            previous = frame.local2global
            index = torch.as_tensor(chosen, device=output.bev.device)
            decoded = output.decoder
            points = denormalize_points(decoded.points[-1][index], config.roi).cpu().numpy().astype(np.float64)
            frame_column.append(np.full(len(chosen), frame.frame_index, dtype=np.int32))
            class_column.append(decoded.logits[-1][index].argmax(-1).cpu().numpy().astype(np.int8))
            score_column.append(decoded.scores[index].cpu().numpy().astype(np.float32))
            track_column.append(state.track_ids.copy())
            polylines.extend(points)
    def joined(parts: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype)

    return predictions_table(dataset, scene_id, joined(frame_column, np.int32), joined(class_column, np.int8),
                             joined(score_column, np.float32), polylines, joined(track_column, np.int64))
