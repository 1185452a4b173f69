"""Builders of hand-made scenes for the city tests: a straight street driven by several scenes."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pyarrow as pa
import pytest

import data_specs.gt_instances
import data_specs.frames
from data_specs.common import points_to_arrow, poses_to_arrow
from histrackmap.geometry.se3 import inverse_se3, se2_matrix, transform_points_2d
from histrackmap.merge import merge_scene


def street_elements(x0: float = -50.0, x1: float = 200.0) -> list[tuple[int, np.ndarray]]:
    """Two dividers, two kerbs along global x and a crossing at x = 60..64: (class id, global points)."""
    x = np.linspace(x0, x1, 251)
    return [(1, np.c_[x, np.full_like(x, 1.75)]), (1, np.c_[x, np.full_like(x, -1.75)]),
            (2, np.c_[x, np.full_like(x, 7.0)]), (2, np.c_[x, np.full_like(x, -7.0)]),
            (0, np.array([[60.0, -6.5], [60.0, 6.5], [64.0, 6.5], [64.0, -6.5], [60.0, -6.5]]))]


def drive(x0_m: float, n_frames: int, step_m: float = 4.0, y_m: float = 0.0) -> np.ndarray:
    return np.stack([se2_matrix(0.0, x0_m + i * step_m, y_m) for i in range(n_frames)])


def frames_table(poses: np.ndarray, scene_id: str, *, start_ns: int = 0, dataset: str = "av2",
                 location: str = "PIT") -> pa.Table:
    n = len(poses)
    arrow = poses_to_arrow(poses)
    return data_specs.frames.validate(pa.table({
        "dataset": [dataset] * n, "scene_id": [scene_id] * n,
        "frame_index": pa.array(np.arange(n), pa.int32()),
        "timestamp_ns": pa.array(start_ns + np.arange(n, dtype=np.int64) * 500_000_000),
        "sample_token": [f"{scene_id}-{i}" for i in range(n)], "location": [location] * n,
        "local2global": arrow, "ego2global": arrow,
        "cameras": pa.array([[] for _ in range(n)], pa.list_(data_specs.frames.CAMERA_TYPE)),
    }))


def observe(poses: np.ndarray, elements: list[tuple[int, np.ndarray]]) -> list[tuple[int, int, int, np.ndarray]]:
    """(frame, class, element index, local points) of every element part inside each frame's 60 x 30 ROI."""
    import shapely

    rows = []
    for frame, pose in enumerate(poses):
        for index, (cls, line) in enumerate(elements):
            local = transform_points_2d(inverse_se3(pose), line)
            geom = shapely.Polygon(local) if cls == 0 else shapely.LineString(local)
            clipped = shapely.clip_by_rect(geom, -30.0, -15.0, 30.0, 15.0)
            for part in shapely.get_parts(clipped):
                if part.is_empty:
                    continue
                coords = shapely.get_coordinates(part.exterior if cls == 0 else part)
                if (cls == 0 and part.area > 1.0) or (cls != 0 and part.length > 0.5):
                    rows.append((frame, cls, index, coords))
    return rows


def predictions_table(rows, scene_id: str, *, score: float = 0.9, dataset: str = "av2") -> pa.Table:
    import data_specs.predictions

    return data_specs.predictions.validate(pa.table({
        "dataset": pa.array([dataset] * len(rows), pa.string()),
        "scene_id": pa.array([scene_id] * len(rows), pa.string()),
        "frame_index": pa.array([r[0] for r in rows], pa.int32()),
        "class_id": pa.array([r[1] for r in rows], pa.int8()),
        "score": pa.array([score] * len(rows), pa.float32()),
        "track_id": pa.array([r[2] for r in rows], pa.int64()),
        "points": points_to_arrow([r[3] for r in rows]),
    }))


def gt_table(rows, scene_id: str, *, dataset: str = "av2") -> pa.Table:
    return data_specs.gt_instances.validate(pa.table({
        "dataset": pa.array([dataset] * len(rows), pa.string()),
        "scene_id": pa.array([scene_id] * len(rows), pa.string()),
        "frame_index": pa.array([r[0] for r in rows], pa.int32()),
        "class_id": pa.array([r[1] for r in rows], pa.int8()),
        "points": points_to_arrow([r[3] for r in rows]),
        "gt_track_id": pa.array([r[2] for r in rows], pa.int64()),
    }))


def street_scene(scene_id: str, x0_m: float, n_frames: int = 20, *, start_ns: int = 0, score: float = 0.9,
                 elements=None, y_m: float = 0.0):
    """(frames, gt_instances, global_map) of a scene driving the street, GT replayed as predictions."""
    elements = street_elements() if elements is None else elements
    poses = drive(x0_m, n_frames, y_m=y_m)
    rows = observe(poses, elements)
    frames = frames_table(poses, scene_id, start_ns=start_ns)
    return frames, gt_table(rows, scene_id), merge_scene(frames, predictions_table(rows, scene_id, score=score))


@pytest.fixture
def city_builders() -> dict[str, Callable]:
    return {"street_elements": street_elements, "drive": drive, "frames": frames_table, "observe": observe,
            "predictions": predictions_table, "gt": gt_table, "street_scene": street_scene}
