"""`evaluate` stage: GT (with tracks), predictions, global map, frames -> `scene_metrics` artifact
(mAP / C-mAP / G-mAP per class and the match records that pool over scenes, metrics.md).

The artifact holds what the metrics are, never how long they took: the compute time lives in the
manifest (`wall_s`, outside the digest), so the same inputs give the same digest on any cache."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from histrackmap.metrics import MetricsConfig, SceneMetrics, evaluate_scene, read_scene_metrics, write_scene_metrics
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.codedigest import stage_code_digest
from pipelines.stages import extract, gt_tracks, merge, predict

NAME = "evaluate"
VERSION = 1


@dataclass(frozen=True)
class EvaluateConfig:
    # the predict stage resolves track ids: C-mAP scores the rows that carry one
    metrics: MetricsConfig = field(default_factory=lambda: MetricsConfig(cmap_derive_track_ids="never"))


def run_evaluate(store: ArtifactStore, extracted: ArtifactRef, gt: ArtifactRef, predicted: ArtifactRef,
                 merged: ArtifactRef, config: EvaluateConfig, *, force: bool = False) -> ArtifactRef:
    def compute(folder: Path) -> dict:
        metrics = evaluate_scene(extract.read_frames(extracted), gt_tracks.read_gt(gt),
                                 predict.read_predictions(predicted), merge.read_global_map(merged), config.metrics)
        write_scene_metrics(metrics, folder)
        return {"scene_id": extracted.meta.get("scene_id")}

    inputs = {"extract": extracted, "gt_tracks": gt, "predict": predicted, "merge": merged}
    return store.run(NAME, VERSION, config=config, inputs=inputs, code=stage_code_digest(__name__),
                     compute=compute, force=force)


def read_metrics(ref: ArtifactRef) -> SceneMetrics:
    return read_scene_metrics(Path(ref.path))
