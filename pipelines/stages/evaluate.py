"""`evaluate` stage: GT (with tracks), predictions, global map, frames -> `scene_metrics` artifact
(mAP / C-mAP / G-mAP per class and the match records that pool over scenes, docs/metrics.md), plus
G-mAP's matching at its middle threshold: `global_gt.parquet` (the rasterised global GT as
GeoParquet outlines, data_specs.global_gt) and `gmap_matches.parquet` (data_specs.gmap_matches),
what the render stage's overlays draw. Segmented G-mAP (`gmap_segment_frames`) writes neither.

The artifact holds what the metrics are, never how long they took: the compute time lives in the
manifest (`wall_s`, outside the digest), so the same inputs give the same digest on any cache."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely

import data_specs.global_gt
import data_specs.gmap_matches
from data_specs.common import read_table, write_table
from data_specs.global_map import geo_metadata
from histrackmap.metrics.gmap import GmapMatch
from histrackmap.metrics.gmap_tables import gmap_tables
from histrackmap.metrics import MetricsConfig, SceneMetrics, evaluate_scene, read_scene_metrics, write_scene_metrics
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.codedigest import stage_code_digest
from pipelines.stages import extract, gt_tracks, merge, predict
from pipelines.toolchain import stage_toolchain

NAME = "evaluate"
VERSION = 2
GLOBAL_GT_FILE = "global_gt.parquet"
MATCHES_FILE = "gmap_matches.parquet"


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
        if metrics.gmap_match is not None:
            _write_match_tables(metrics, metrics.gmap_match, merged.meta.get("frame", ""), folder)
        return {"scene_id": extracted.meta.get("scene_id")}

    inputs = {"extract": extracted, "gt_tracks": gt, "predict": predicted, "merge": merged}
    return store.run(NAME, VERSION, config=config, inputs=inputs, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__),
                     compute=compute, force=force)


def _write_match_tables(metrics: SceneMetrics, match: GmapMatch, frame_name: str, folder: Path) -> None:
    global_gt, matches = gmap_tables(match, metrics.dataset, metrics.scene_id)
    geoms = shapely.from_wkb(global_gt.column("geometry").to_numpy(zero_copy_only=False))
    bounds = shapely.bounds(geoms) if len(geoms) else np.zeros((0, 4))
    bounds = bounds[np.isfinite(bounds).all(axis=1)]
    bbox = [float(bounds[:, 0].min()), float(bounds[:, 1].min()), float(bounds[:, 2].max()),
            float(bounds[:, 3].max())] if len(bounds) else None
    types = sorted({g.geom_type for g in geoms})
    global_gt = global_gt.replace_schema_metadata({**(global_gt.schema.metadata or {}),
                                                   **geo_metadata(frame_name or "global", types, bbox)})
    write_table(global_gt, folder / GLOBAL_GT_FILE)  # validated by gmap_tables; the geo key kept
    write_table(matches, folder / MATCHES_FILE)


def read_match_tables(ref: ArtifactRef) -> tuple[pa.Table, pa.Table] | None:
    """(global_gt, gmap_matches) of an evaluate artifact, None where it has none (segmented G-mAP)."""
    if GLOBAL_GT_FILE not in ref.files or MATCHES_FILE not in ref.files:
        return None
    return (data_specs.global_gt.validate(read_table(ref.file(GLOBAL_GT_FILE)), source=str(ref.file(GLOBAL_GT_FILE))),
            data_specs.gmap_matches.validate(read_table(ref.file(MATCHES_FILE)), source=str(ref.file(MATCHES_FILE))))


def read_metrics(ref: ArtifactRef) -> SceneMetrics:
    return read_scene_metrics(Path(ref.path))
