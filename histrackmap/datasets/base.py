"""Records and errors shared by the extractors."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from data_specs import frames as frames_spec
from data_specs import gt_instances as gt_spec
from data_specs.common import points_to_arrow, poses_to_arrow
from histrackmap.types import ROI_60X30, Roi

DATASETS = ("nuscenes", "av2")
SPLITS: dict[str, tuple[str, ...]] = {
    # official splits, then StreamMapNet's geographically disjoint newsplit
    "nuscenes": ("train", "val", "mini_train", "mini_val", "newsplit_train", "newsplit_val"),
    # AV2 official folders, newsplit lists, and MapTR's oldsplit val frame list
    "av2": ("train", "val", "test", "newsplit_train", "newsplit_val", "oldsplit_val"),
}


class DatasetError(ValueError):
    """Bad dataset input. The message names the file, the scene and the field."""

    def __init__(self, problem: str, *, path: Path | str | None = None, scene_id: str | None = None,
                 field_name: str | None = None):
        self.problem = problem
        self.path = None if path is None else str(path)
        self.scene_id = scene_id
        self.field_name = field_name
        parts = []
        if self.path:
            parts.append(self.path)
        if scene_id:
            parts.append(f"scene {scene_id}")
        if field_name:
            parts.append(f"field {field_name}")
        prefix = ": ".join([", ".join(parts)]) if parts else ""
        super().__init__(f"{prefix}: {problem}" if prefix else problem)


def check_dataset_and_split(dataset: str, split: str) -> None:
    if dataset not in SPLITS:
        raise DatasetError(f"unknown dataset {dataset!r} (known: {', '.join(DATASETS)})")
    if split not in SPLITS[dataset]:
        raise DatasetError(f"unknown {dataset} split {split!r} (known: {', '.join(SPLITS[dataset])})")


@dataclass(frozen=True)
class ExtractConfig:
    """What an extraction depends on besides the dataset files (part of the cache key)."""

    roi: Roi = ROI_60X30
    av2_interval: int = 4  # every 4th eligible LiDAR sweep, starting with the first
    av2_camera_sync_ns: int = 25_000_000  # all 7 ring cameras within 25 ms of the sweep
    oldsplit_frames: bool = False  # AV2: use MapTR's frame list instead of the interval rule

    def __post_init__(self) -> None:
        if self.av2_interval < 1:
            raise ValueError(f"av2_interval must be >= 1, got {self.av2_interval}")


@dataclass(frozen=True)
class SceneInfo:
    """One scene (nuScenes scene, AV2 log) of a dataset split."""

    dataset: str
    scene_id: str
    location: str
    n_frames: int
    files: tuple[str, ...] = field(default=(), compare=False)  # dataset files it reads (cache fingerprint)


@dataclass(frozen=True)
class ExtractedScene:
    """`frames` and `gt_instances` tables (data_specs) of one scene, `gt_track_id` still null;
    `map_repairs`: the reference converter's repairs of the source map this scene's GT went
    through, counted per kind (`histrackmap.datasets.validate`)."""

    frames: pa.Table
    gt_instances: pa.Table
    map_repairs: Mapping[str, int] = field(default_factory=dict)


def frames_table(dataset: str, scene_id: str, location: str, timestamps_ns: Sequence[int] | NDArray[np.int64],
                 sample_tokens: Sequence[str], local2global: NDArray[np.float64], ego2global: NDArray[np.float64],
                 cameras: Sequence[list[dict]]) -> pa.Table:
    """A validated `frames` table of one scene: frame_index 0, 1, ... in the order given.

    `local2global`, `ego2global`: (K, 4, 4); `cameras`: per keyframe, the camera structs
    (`data_specs.frames.CAMERA_TYPE` fields).
    """
    n = len(timestamps_ns)
    table = pa.table({
        "dataset": pa.array([dataset] * n, pa.string()),
        "scene_id": pa.array([scene_id] * n, pa.string()),
        "frame_index": pa.array(np.arange(n, dtype=np.int32)),
        "timestamp_ns": pa.array(np.asarray(timestamps_ns, dtype=np.int64)),
        "sample_token": pa.array(list(sample_tokens), pa.string()),
        "location": pa.array([location] * n, pa.string()),
        "local2global": poses_to_arrow(np.asarray(local2global).reshape(n, 4, 4)),
        "ego2global": poses_to_arrow(np.asarray(ego2global).reshape(n, 4, 4)),
        "cameras": pa.array(list(cameras), type=frames_spec.SCHEMA.field("cameras").type),
    }, schema=frames_spec.SCHEMA)
    return frames_spec.validate(table, source=f"{dataset} scene {scene_id} frames")


def gt_instances_table(dataset: str, scene_id: str, frame_index: Sequence[int], class_id: Sequence[int],
                       points: Sequence[NDArray[np.float64]]) -> pa.Table:
    """A validated `gt_instances` table of one scene (gt_track_id null), rows in the order given."""
    n = len(points)
    table = pa.table({
        "dataset": pa.array([dataset] * n, pa.string()),
        "scene_id": pa.array([scene_id] * n, pa.string()),
        "frame_index": pa.array(np.asarray(frame_index, dtype=np.int32)),
        "class_id": pa.array(np.asarray(class_id, dtype=np.int8)),
        "points": points_to_arrow(points),
        "gt_track_id": pa.nulls(n, pa.int64()),
    }, schema=gt_spec.SCHEMA)
    return gt_spec.validate(table, source=f"{dataset} scene {scene_id} gt_instances")
