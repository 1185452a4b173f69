"""`evaluate` stage: GT (with tracks), predictions, global map, frames -> `scene_metrics` artifact
(mAP / C-mAP / G-mAP per class and the match records that pool over scenes, metrics.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.stages import extract, gt_tracks, merge, predict
from pipelines.stages.common import code_digest

NAME = "evaluate"
VERSION = 1
CODE_MODULES = ("histrackmap.metrics", "histrackmap.geometry", "data_specs", "pipelines.stages.evaluate")


def _default_metrics_config() -> Any:
    from histrackmap.metrics import MetricsConfig

    return MetricsConfig(cmap_derive_track_ids="never")  # the predict stage resolves track ids


@dataclass(frozen=True)
class EvaluateConfig:
    metrics: Any = field(default_factory=_default_metrics_config)  # histrackmap.metrics.MetricsConfig


def run_evaluate(store: ArtifactStore, extracted: ArtifactRef, gt: ArtifactRef, predicted: ArtifactRef,
                 merged: ArtifactRef, config: EvaluateConfig, *, force: bool = False) -> ArtifactRef:
    def compute(folder: Path) -> dict:
        from histrackmap.metrics import evaluate_scene, write_scene_metrics

        metrics = evaluate_scene(extract.read_frames(extracted), gt_tracks.read_gt(gt),
                                 predict.read_predictions(predicted), merge.read_global_map(merged), config.metrics)
        write_scene_metrics(metrics, folder)
        return {"scene_id": extracted.meta.get("scene_id")}

    inputs = {"extract": extracted, "gt_tracks": gt, "predict": predicted, "merge": merged}
    return store.run(NAME, VERSION, config=config, inputs=inputs, code=code_digest(*CODE_MODULES),
                     compute=compute, force=force)


def read_metrics(ref: ArtifactRef) -> Any:
    from histrackmap.metrics import read_scene_metrics

    return read_scene_metrics(Path(ref.path))
