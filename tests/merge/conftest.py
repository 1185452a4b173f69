"""Builders of small real `frames` / `predictions` tables for the merge tests."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pyarrow as pa
import pytest

import data_specs.frames
import data_specs.predictions
from data_specs.common import points_to_arrow, poses_to_arrow
from histrackmap.geometry.se3 import inverse_se3, se2_matrix, transform_points_2d


def make_frames(global_SE3_local: np.ndarray, *, scene_id: str = "scene-a", dataset: str = "av2",
                location: str = "PIT") -> pa.Table:
    n = len(global_SE3_local)
    poses = poses_to_arrow(global_SE3_local)
    return data_specs.frames.validate(pa.table({
        "dataset": [dataset] * n,
        "scene_id": [scene_id] * n,
        "frame_index": pa.array(np.arange(n), pa.int32()),
        "timestamp_ns": pa.array(np.arange(n, dtype=np.int64) * 100_000_000),
        "sample_token": [f"tok{i}" for i in range(n)],
        "location": [location] * n,
        "local2global": poses,
        "ego2global": poses,
        "cameras": pa.array([[] for _ in range(n)], pa.list_(data_specs.frames.CAMERA_TYPE)),
    }))


def make_predictions(rows: Sequence[tuple[int, int, float, int | None, np.ndarray]], *, scene_id: str = "scene-a",
                     dataset: str = "av2") -> pa.Table:
    """rows: (frame_index, class_id, score, track_id, local points (n, 2)), in frame order."""
    return data_specs.predictions.validate(pa.table({
        "dataset": [dataset] * len(rows),
        "scene_id": [scene_id] * len(rows),
        "frame_index": pa.array([r[0] for r in rows], pa.int32()),
        "class_id": pa.array([r[1] for r in rows], pa.int8()),
        "score": pa.array([r[2] for r in rows], pa.float32()),
        "track_id": pa.array([r[3] for r in rows], pa.int64()),
        "points": points_to_arrow([np.asarray(r[4], dtype=np.float64) for r in rows]),
    }))


def to_local(global_SE3_local: np.ndarray, points_global: np.ndarray) -> np.ndarray:
    return transform_points_2d(inverse_se3(global_SE3_local), np.asarray(points_global, dtype=np.float64))


def straight_drive(n_frames: int, step_m: float, *, yaw_rad: float = 0.0, x0_m: float = 0.0) -> np.ndarray:
    """Poses of an ego driving along global x (then rotated by yaw about the origin)."""
    return np.stack([se2_matrix(yaw_rad, 0.0, 0.0) @ se2_matrix(0.0, x0_m + i * step_m, 0.0) for i in range(n_frames)])


@pytest.fixture
def scene_builders() -> dict[str, Callable]:
    return {"frames": make_frames, "predictions": make_predictions, "to_local": to_local,
            "straight_drive": straight_drive}
