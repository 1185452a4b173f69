"""The one predictor interface the `predict` stage calls: a scene in, its predictions out (docs/pipeline.md).

Every predictor (`replay.ReplayPredictor`, `simulate.SimulatePredictor`, the network's
`histrackmap.model.predictor.NetworkPredictor`) is a frozen dataclass built from its typed settings
(`pipelines.stages.predict.PredictConfig.build_predictor()` picks the one the run names) and satisfies
`Predictor`. Track ids are not the predictor's business beyond its own: the stage resolves the
missing ones afterwards (`histrackmap.metrics.track_ids.resolve_track_ids`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import pyarrow as pa
import pyarrow.compute as pc

from data_specs import predictions as predictions_spec


class PredictorError(ValueError):
    """A predictor cannot produce predictions for a scene; the message names file / scene / field."""


@dataclass(frozen=True)
class SceneInputs:
    """What a predictor may read of one scene: its `frames`, its `gt_instances` (given only to a
    predictor that `needs_gt`: the simulator) and the dataset root its frames' images are under."""

    frames: pa.Table
    gt_instances: pa.Table | None = None
    dataroot: Path | None = None


@dataclass(frozen=True)
class ScenePredictions:
    """A predictor's table (data_specs.predictions, `track_id` where the predictor knows it) and what
    the artifact manifest says about how it was made (replay: the file's format and what it lacked;
    the network: the device it ran on)."""

    predictions: pa.Table
    notes: Mapping[str, Any] = field(default_factory=dict)


@runtime_checkable
class Predictor(Protocol):
    """What the `predict` stage calls, once per scene.

    - `name`: "replay", "simulate", "histrackmap" (the manifest and reports say `predictor=<name>`);
    - `needs_gt`: the stage must pass the scene's `gt_instances` (only the simulator);
    - `predict_scene(scene)`: the scene's predictions, one row per element per frame.
    """

    @property
    def name(self) -> str: ...

    @property
    def needs_gt(self) -> bool: ...

    def predict_scene(self, scene: SceneInputs) -> ScenePredictions: ...


def scene_of(frames: pa.Table) -> tuple[str, str]:
    """(dataset, scene_id) of a one-scene frames table; raises PredictorError otherwise."""
    if len(frames) == 0:
        raise PredictorError("the frames table is empty")
    scenes = pc.unique(frames.column("scene_id")).to_pylist()
    datasets = pc.unique(frames.column("dataset")).to_pylist()
    if len(scenes) != 1 or len(datasets) != 1:
        raise PredictorError(f"a predictor works on one scene; frames hold scenes {scenes[:3]} of {datasets}")
    return str(datasets[0]), str(scenes[0])


def check_scene_predictions(predictions: pa.Table, frames: pa.Table, *, source: str | None = None) -> pa.Table:
    """Validate a predictor's output against the contract and the scene's frames."""
    table = predictions_spec.validate(predictions, source=source)
    if len(table) == 0:
        return table
    dataset, scene_id = scene_of(frames)
    where = f"{source}: " if source else ""
    other = set(pc.unique(table.column("scene_id")).to_pylist()) - {scene_id}
    if other:
        raise PredictorError(f"{where}predictions of scene(s) {sorted(other)[:3]} returned for scene {scene_id}")
    known = set(frames.column("frame_index").to_pylist())
    extra = set(pc.unique(table.column("frame_index")).to_pylist()) - known
    if extra:
        raise PredictorError(f"{where}scene {scene_id}: predictions.frame_index {min(extra)} is not a frame of the scene")
    return table
