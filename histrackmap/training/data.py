"""Training data: extracted scenes, clip sampling, and frames decoded once.

An extracted dataset is a folder of `<scene_id>/` folders holding `frames.parquet` and
`gt_instances.parquet` (what `python -m pipelines extract` writes, `gt_track_id` filled so that
track queries can be supervised), plus the dataset root the frames' `image_path`s are relative to.

A clip (MapTracker) is `clip_frames` (5) frames of one scene, sorted, sampled from a window of
`clip_span` (10) consecutive frames: the window's first frame plus `clip_frames - 1` others.
`SceneFrameCache` decodes each frame's images and builds its targets once and keeps them (uint8
images at the network's size: a few hundred MB for the demo's 480 frames), so a step never waits
on JPEG decoding after the first epoch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from data_specs import frames as frames_spec
from data_specs import gt_instances as gt_spec
from data_specs.common import points_to_list, read_table
from histrackmap.fileio import sha256_file
from histrackmap.model.config import ModelConfig
from histrackmap.model.inputs import FrameImages, SceneFrame, load_frame_images, scene_frames
from histrackmap.model.model import EncodedFrame
from histrackmap.training.targets import FrameTargets, build_targets

log = logging.getLogger(__name__)

FRAMES_FILE = "frames.parquet"
GT_FILE = "gt_instances.parquet"


@dataclass(frozen=True)
class TrainingScene:
    """One extracted scene: its frames (in order) and GT rows grouped per frame."""

    folder: Path
    frames: list[SceneFrame]
    gt_polylines: dict[int, list[np.ndarray]]
    gt_classes: dict[int, np.ndarray]
    gt_track_ids: dict[int, np.ndarray]

    @property
    def scene_id(self) -> str:
        return self.frames[0].scene_id if self.frames else self.folder.name

    @classmethod
    def load(cls, folder: Path) -> "TrainingScene":
        """The scene of an extracted folder (`frames.parquet` + `gt_instances.parquet`)."""
        return cls.from_files(Path(folder) / FRAMES_FILE, Path(folder) / GT_FILE)

    @classmethod
    def from_files(cls, frames_path: Path, gt_path: Path) -> "TrainingScene":
        """The scene of a frames and a gt_instances Parquet file (e.g. two artifacts of the pipeline)."""
        folder = Path(frames_path).parent
        frames = read_table(frames_path, validate=frames_spec.validate)
        gt = read_table(gt_path, validate=gt_spec.validate)
        frame_of = gt.column("frame_index").to_numpy()
        polylines = points_to_list(gt.column("points"))
        classes = gt.column("class_id").to_numpy().astype(np.int64)
        ids = pc.fill_null(gt.column("gt_track_id"), -1).to_numpy().astype(np.int64)
        if len(gt) and (ids < 0).all():
            log.warning("%s: gt_track_id is null: track queries cannot be supervised (extract with track ids)",
                        folder)
        by_frame: dict[int, np.ndarray] = {int(f): np.flatnonzero(frame_of == f) for f in np.unique(frame_of)}
        return cls(folder=folder, frames=scene_frames(frames),
                   gt_polylines={f: [polylines[k] for k in rows] for f, rows in by_frame.items()},
                   gt_classes={f: classes[rows] for f, rows in by_frame.items()},
                   gt_track_ids={f: ids[rows] for f, rows in by_frame.items()})

    def targets(self, config: ModelConfig, frame_index: int) -> FrameTargets:
        return build_targets(config, self.gt_polylines.get(frame_index, []),
                             self.gt_classes.get(frame_index, np.zeros(0, dtype=np.int64)),
                             self.gt_track_ids.get(frame_index))


def find_scene_folders(extracted: Path) -> list[Path]:
    """Folders under `extracted` (itself or one level down) holding frames + gt_instances Parquet."""
    extracted = Path(extracted)
    candidates = [extracted] + sorted(p for p in extracted.iterdir() if p.is_dir()) if extracted.is_dir() else []
    folders = [p for p in candidates if (p / FRAMES_FILE).is_file() and (p / GT_FILE).is_file()]
    if not folders:
        raise FileNotFoundError(f"{extracted}: no <scene>/{FRAMES_FILE} + {GT_FILE} found (run `pipelines extract`)")
    return folders


def load_scenes(extracted: Path) -> list[TrainingScene]:
    """Every extracted scene under `extracted` that has frames, in folder-name order."""
    scenes = [TrainingScene.load(folder) for folder in find_scene_folders(extracted)]
    return [scene for scene in scenes if scene.frames]


def data_fingerprint(folders: Sequence[Path]) -> str:
    """sha256 over the (folder name, frames sha256, gt sha256) of every training scene."""
    return files_fingerprint([(folder.name, folder / FRAMES_FILE, folder / GT_FILE) for folder in folders])


def files_fingerprint(scenes: Sequence[tuple[str, Path, Path]]) -> str:
    """`data_fingerprint` of `(scene name, frames file, gt file)` triples, in name order."""
    digest = hashlib.sha256()
    for name, frames_path, gt_path in sorted(scenes, key=lambda entry: entry[0]):
        digest.update(f"{name}:{sha256_file(frames_path)}:{sha256_file(gt_path)}\n".encode())
    return digest.hexdigest()


def clip_from(start: int, num_frames: int, rng: np.random.Generator, clip_frames: int, clip_span: int) -> list[int]:
    """Sorted positions of the clip that starts at `start`: it plus `clip_frames - 1` others of the
    `clip_span` frames from it (fewer near the scene's end, where the window is cut)."""
    if not 0 <= start < num_frames:
        raise ValueError(f"clip start {start} is outside the scene's {num_frames} frames")
    span = min(clip_span, num_frames - start)
    count = min(clip_frames, span)
    others = rng.choice(np.arange(start + 1, start + span), size=count - 1, replace=False) if count > 1 else []
    return sorted([start, *map(int, others)])


@dataclass(frozen=True)
class ClipFrame:
    """One frame of a training clip, everything decoded: images, targets and its global pose
    (`features`: its encoder output computed beforehand, for stages that freeze the encoder)."""

    scene_id: str
    frame_index: int
    images: FrameImages
    targets: FrameTargets
    local2global: np.ndarray  # (4, 4)
    features: EncodedFrame | None = None


FrameKey = tuple[int, int]  # (scene index, position in the scene)


class SceneFrameCache:
    """Decoded frames of the training scenes, each read from disk once (`keep` False: never kept).

    `features`: per frame key, its encoder output computed beforehand (`training.features`); the frames
    then carry it and the network skips its encoder (stage 2 on a frozen BEV)."""

    def __init__(self, scenes: Sequence[TrainingScene], dataroot: Path, config: ModelConfig, *,
                 keep: bool = True, features: Mapping[FrameKey, EncodedFrame] | None = None) -> None:
        self.scenes = list(scenes)
        self.dataroot = Path(dataroot)
        self.config = config
        self.keep = keep
        self.features = features
        self._frames: dict[FrameKey, ClipFrame] = {}

    def with_features(self, features: Mapping[FrameKey, EncodedFrame] | None) -> "SceneFrameCache":
        """The same scenes (and the frames decoded so far) with `features` attached (None: detached)."""
        other = SceneFrameCache(self.scenes, self.dataroot, self.config, keep=self.keep, features=features)
        other._frames = self._frames
        return other

    def keys(self) -> list[FrameKey]:
        """Every frame key, scene by scene in frame order."""
        return [(s, p) for s, scene in enumerate(self.scenes) for p in range(len(scene.frames))]

    def frame(self, scene_index: int, position: int) -> ClipFrame:
        key = (scene_index, position)
        item = self._decoded(key)
        if self.features is None:
            return item
        if key not in self.features:
            raise KeyError(f"scene {item.scene_id} frame {item.frame_index}: no precomputed features")
        return dataclasses.replace(item, features=self.features[key])

    def _decoded(self, key: FrameKey) -> ClipFrame:
        scene_index, position = key
        cached = self._frames.get(key)
        if cached is not None:
            return cached
        scene = self.scenes[scene_index]
        frame = scene.frames[position]
        item = ClipFrame(scene.scene_id, frame.frame_index, load_frame_images(frame, self.dataroot, self.config),
                         scene.targets(self.config, frame.frame_index), frame.local2global)
        if self.keep:
            self._frames[key] = item
        return item

    def clip(self, scene_index: int, positions: Sequence[int]) -> list[ClipFrame]:
        return [self.frame(scene_index, int(p)) for p in positions]


__all__ = ["ClipFrame", "FrameKey", "FRAMES_FILE", "GT_FILE", "SceneFrameCache", "TrainingScene", "clip_from", "data_fingerprint",
           "files_fingerprint", "find_scene_folders", "load_scenes"]
