"""Table builders for the metrics tests: small scenes written as real data_specs tables."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pytest
import shapely

from data_specs import frames as frames_spec
from data_specs import global_map as global_map_spec
from data_specs import gt_instances as gt_spec
from data_specs import predictions as pred_spec
from data_specs.common import points_to_arrow, poses_to_arrow
from histrackmap.geometry.se3 import se2_matrix


def make_frames(n_frames: int, scene_id: str = "scene-a", dataset: str = "nuscenes",
                poses: list[np.ndarray] | None = None) -> pa.Table:
    """Frames 0..n-1, 0.5 s apart; identity local2global unless `poses` are given."""
    if poses is None:
        poses = [np.eye(4)] * n_frames
    poses_arr = np.stack(poses)
    return pa.table({
        "dataset": [dataset] * n_frames, "scene_id": [scene_id] * n_frames,
        "frame_index": pa.array(np.arange(n_frames), pa.int32()),
        "timestamp_ns": pa.array(np.arange(n_frames, dtype=np.int64) * 500_000_000 + 10**15),
        "sample_token": [f"{scene_id}-{i}" for i in range(n_frames)], "location": ["test"] * n_frames,
        "local2global": poses_to_arrow(poses_arr), "ego2global": poses_to_arrow(poses_arr),
        "cameras": pa.array([[] for _ in range(n_frames)], pa.list_(frames_spec.CAMERA_TYPE)),
    }, schema=frames_spec.SCHEMA)


def make_gt(rows: list[tuple], scene_id: str = "scene-a", dataset: str = "nuscenes") -> pa.Table:
    """rows: (frame_index, class_id, points[, gt_track_id])."""
    return pa.table({
        "dataset": [dataset] * len(rows), "scene_id": [scene_id] * len(rows),
        "frame_index": pa.array([r[0] for r in rows], pa.int32()),
        "class_id": pa.array([r[1] for r in rows], pa.int8()),
        "points": points_to_arrow([np.asarray(r[2], dtype=np.float64) for r in rows]),
        "gt_track_id": pa.array([r[3] if len(r) > 3 else None for r in rows], pa.int64()),
    }, schema=gt_spec.SCHEMA)


def make_pred(rows: list[tuple], scene_id: str = "scene-a", dataset: str = "nuscenes") -> pa.Table:
    """rows: (frame_index, class_id, score, points[, track_id])."""
    return pa.table({
        "dataset": [dataset] * len(rows), "scene_id": [scene_id] * len(rows),
        "frame_index": pa.array([r[0] for r in rows], pa.int32()),
        "class_id": pa.array([r[1] for r in rows], pa.int8()),
        "score": pa.array([r[2] for r in rows], pa.float32()),
        "track_id": pa.array([r[4] if len(r) > 4 else None for r in rows], pa.int64()),
        "points": points_to_arrow([np.asarray(r[3], dtype=np.float64) for r in rows]),
    }, schema=pred_spec.SCHEMA)


def make_global_map(rows: list[tuple], scene_id: str = "scene-a", dataset: str = "nuscenes") -> pa.Table:
    """rows: (instance_id, class_id, score, shapely geometry in the global frame)."""
    geoms = [r[3] for r in rows]
    table = pa.table({
        "dataset": [dataset] * len(rows), "scene_id": [scene_id] * len(rows),
        "instance_id": pa.array([r[0] for r in rows], pa.int64()),
        "class_id": pa.array([r[1] for r in rows], pa.int8()),
        "score": pa.array([r[2] for r in rows], pa.float32()),
        "n_frames": pa.array([1] * len(rows), pa.int32()),
        "first_frame": pa.array([0] * len(rows), pa.int32()),
        "last_frame": pa.array([0] * len(rows), pa.int32()),
        "geometry": pa.array([shapely.to_wkb(g) for g in geoms], pa.binary()),
    }, schema=global_map_spec.SCHEMA)
    types = [g.geom_type for g in geoms] or ["LineString"]
    meta = global_map_spec.geo_metadata("test global frame", types, None)
    return table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})


def line(x0: float, y0: float, x1: float, y1: float, n: int = 2) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=1)


@pytest.fixture
def tables() -> SimpleNamespace:
    return SimpleNamespace(frames=make_frames, gt=make_gt, pred=make_pred, global_map=make_global_map,
                           line=line, se2=se2_matrix)
