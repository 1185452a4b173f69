"""Validation of a network on held-out extracted scenes with the project's own metrics.

`ValidationScenes.load(extracted, dataroot)` reads the scenes once (frames, GT with track ids) and
keeps their decoded images after the first pass; `validate(model, scenes)` runs the network over
every scene as the `histrackmap` predictor does (every query, its tracks marked) and scores the
predictions like the pipeline's evaluate stage: mAP ranks every query, C-mAP uses the network's own
track ids, G-mAP the merge of its tracks (`histrackmap.merge.merge_scene`). Pooled over the scenes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import torch

from data_specs import frames as frames_spec
from data_specs import gt_instances as gt_spec
from data_specs.common import read_table
from histrackmap.training.data import FRAMES_FILE, GT_FILE, find_scene_folders
from histrackmap.model.inputs import FrameImages, SceneFrame, load_frame_images
from histrackmap.model.model import EncodedFrame, HisTrackMap
from histrackmap.model.predictor import run_scene
from histrackmap.metrics.config import REPORT_NAMES, SHORT_CLASS
from histrackmap.types import MapClass


@dataclass
class ValidationScenes:
    """Held-out scenes: `(frames, gt_instances)` per scene, the image root, decoded images kept."""

    scenes: list[tuple[pa.Table, pa.Table]]
    dataroot: Path
    _images: dict[tuple[str, int, str], FrameImages] = field(default_factory=dict, repr=False)

    @classmethod
    def from_files(cls, scenes: list[tuple[Path, Path]], dataroot: Path) -> "ValidationScenes":
        """From `(frames file, gt_instances file)` pairs (e.g. the pipeline's artifacts)."""
        return cls([(read_table(f, validate=frames_spec.validate), read_table(g, validate=gt_spec.validate))
                    for f, g in scenes], Path(dataroot))

    @classmethod
    def load(cls, extracted: Path, dataroot: Path, scene_ids: tuple[str, ...] = ()) -> "ValidationScenes":
        scenes = []
        for folder in find_scene_folders(extracted):
            if scene_ids and folder.name not in scene_ids:
                continue
            scenes.append((read_table(folder / FRAMES_FILE, validate=frames_spec.validate),
                           read_table(folder / GT_FILE, validate=gt_spec.validate)))
        if not scenes:
            raise FileNotFoundError(f"{extracted}: no validation scene found")
        return cls(scenes, Path(dataroot))

    def images(self, model: HisTrackMap, frame: SceneFrame) -> FrameImages:
        key = (frame.scene_id, frame.frame_index, model.config.name + str(model.image_hw))
        if key not in self._images:
            self._images[key] = load_frame_images(frame, self.dataroot, model.config)
        return self._images[key]


def validate(model: HisTrackMap, scenes: ValidationScenes, *, metrics: tuple[str, ...] = ("map",),
             device: torch.device | str = "cpu", pose_noise_t_m: float = 0.0, pose_noise_r_rad: float = 0.0,
             seed: int = 0, features: Callable[[SceneFrame], EncodedFrame] | None = None) -> dict[str, Any]:
    """Pooled `mAP` (and `CmAP`, `GmAP` when asked) with per-class APs, as fractions, plus the mean
    number of queries above 0.4 per frame (`n_above_0.4`) and the seconds it took. `features`: each
    frame's encoder output computed beforehand (see `predictor.run_scene`)."""
    from histrackmap.merge import merge_scene
    from histrackmap.metrics import MetricsConfig, evaluate_scene, pool

    started = time.perf_counter()
    config = MetricsConfig(roi=model.config.roi, metrics=metrics, cmap_derive_track_ids="never")
    results = []
    above = frames = 0
    for frame_table, gt in scenes.scenes:
        predictions = run_scene(model, frame_table, scenes.dataroot, device=device, pose_noise_t_m=pose_noise_t_m,
                                pose_noise_r_rad=pose_noise_r_rad, seed=seed,
                                images=lambda frame: scenes.images(model, frame), features=features)
        global_map = merge_scene(frame_table, predictions) if "gmap" in metrics else None
        results.append(evaluate_scene(frame_table, gt, predictions, global_map, config))
        above += int((predictions.column("score").to_numpy() >= 0.4).sum())
        frames += frame_table.num_rows
    summary = pool(results)
    out: dict[str, Any] = {}
    for metric in metrics:
        mean_name, prefix = REPORT_NAMES[metric]
        out[mean_name] = summary.mean(metric)
        for label, ap in summary.metrics[metric].class_aps().items():
            out[f"{prefix}_{SHORT_CLASS[int(MapClass.from_label(label))]}"] = ap
    out["n_above_0.4"] = above / max(1, frames)
    out["val_seconds"] = time.perf_counter() - started
    return out


__all__ = ["ValidationScenes", "validate"]
