"""Records and errors shared by the extractors."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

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
    """`frames` and `gt_instances` tables (data_specs) of one scene, `gt_track_id` still null."""

    frames: pa.Table
    gt_instances: pa.Table
