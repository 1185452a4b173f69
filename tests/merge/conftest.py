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
        "dataset": pa.array([dataset] * len(rows), pa.string()),
        "scene_id": pa.array([scene_id] * len(rows), pa.string()),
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




def clip_to_roi(global_SE3_local: np.ndarray, polyline_global: np.ndarray) -> list[np.ndarray]:
    """The parts of a global polyline inside the 60 x 30 ROI of a frame, in that frame."""
    import shapely

    local = to_local(global_SE3_local, polyline_global)
    clipped = shapely.clip_by_rect(shapely.linestrings(local), -30.0, -15.0, 30.0, 15.0)
    parts = [clipped] if isinstance(clipped, shapely.LineString) else list(getattr(clipped, "geoms", []))
    return [shapely.get_coordinates(part) for part in parts if not part.is_empty and part.length > 0.5]


def curved_scene(n_frames: int = 20, *, seed: int = 0, noise_m: float = 0.1, resample: bool = True):
    """A curved road with lane dividers, kerbs with a corner, a ring island and two crossings.

    Lines are observed as 20 points evenly spaced (a model's output) or, with `resample=False`,
    as clipped (ground truth). Returns (poses (n, 4, 4), prediction rows with track id =
    element index, elements).
    """
    from histrackmap.geometry.polyline import resample_polyline

    rng = np.random.default_rng(seed)
    s = np.linspace(-40.0, 120.0, 161)
    centre = np.c_[s, 8.0 * np.sin(s / 45.0)]
    tangent = np.gradient(centre, axis=0)
    normal = np.c_[-tangent[:, 1], tangent[:, 0]] / np.linalg.norm(tangent, axis=1)[:, None]
    elements: list[tuple[int, np.ndarray]] = []
    for offset in (-1.75, 1.75):
        elements.append((1, centre + offset * normal))
    kerb = centre + 7.0 * normal
    corner = np.array([[kerb[80, 0], kerb[80, 1] + 12.0]])  # the kerb turns into a side street
    elements.append((2, np.concatenate([kerb[:81], corner])))
    elements.append((2, centre - 7.0 * normal))
    ring = np.linspace(0, 2 * np.pi, 25)
    island = np.c_[35 + 3 * np.cos(ring), 8.0 * np.sin(35 / 45.0) - 11 + 2 * np.sin(ring)]
    elements.append((2, island))
    for x in (20.0, 70.0):
        i = int(np.searchsorted(s, x))
        a, b = centre[i] - 6.5 * normal[i], centre[i] + 6.5 * normal[i]
        along = tangent[i] / np.linalg.norm(tangent[i]) * 2.0
        elements.append((0, np.array([a, b, b + along, a + along, a])))
    poses = []
    for k in range(n_frames):
        i = 40 + int(k * 80 / max(n_frames - 1, 1))
        yaw = float(np.arctan2(tangent[i, 1], tangent[i, 0]))
        poses.append(se2_matrix(yaw, centre[i, 0] - 1.75 * normal[i, 0], centre[i, 1] - 1.75 * normal[i, 1]))
    poses = np.stack(poses)
    rows = []
    for frame, pose in enumerate(poses):
        for track, (cls, polyline) in enumerate(elements):
            for part in clip_to_roi(pose, polyline):
                points = resample_polyline(part, 20) if cls != 0 and resample else part
                points = points + rng.normal(0.0, noise_m, (1, 2)) + rng.normal(0.0, noise_m / 3, points.shape)
                rows.append((frame, cls, float(rng.uniform(0.4, 1.0)), track, points))
    return poses, rows, elements


@pytest.fixture
def scene_builders() -> dict[str, Callable]:
    """The builders above, for the test modules (conftest is not importable under importlib mode)."""
    return {"frames": make_frames, "predictions": make_predictions, "to_local": to_local,
            "straight_drive": straight_drive, "clip_to_roi": clip_to_roi, "curved_scene": curved_scene}
