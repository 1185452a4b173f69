"""The one predictor interface: a scene's `frames` in, its `predictions` out (docs/pipeline.md)."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import pyarrow as pa
import pyarrow.compute as pc

from data_specs import predictions as predictions_spec


class PredictorError(ValueError):
    """A predictor cannot produce predictions for a scene; the message names file / scene / field."""


@runtime_checkable
class Predictor(Protocol):
    """What the `predict` stage calls, once per scene.

    - `name`: "replay", "simulate", "histrackmap", ... (reports say `predictor=<name>`);
    - `needs_gt`: the stage must pass the scene's `gt_instances` (only the simulator);
    - `config_dict()`: JSON-able settings for the artifact manifest and the cache key;
    - `predict_scene(frames, gt_instances)`: the scene's predictions (data_specs.predictions), one
      row per element per frame, `track_id` filled where the predictor knows it.
    """

    name: str
    needs_gt: bool

    def config_dict(self) -> dict[str, Any]: ...

    def predict_scene(self, frames: pa.Table, gt_instances: pa.Table | None = None) -> pa.Table: ...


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
