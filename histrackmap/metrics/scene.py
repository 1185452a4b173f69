"""Per-scene evaluation, the `scene_metrics` artifact, and pooling over scenes."""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from data_specs import global_map as global_map_spec
from data_specs.common import write_table
from histrackmap.fileio import atomic_folder, atomic_write_json
from histrackmap.metrics.config import REPORT_NAMES, SHORT_CLASS, MetricsConfig, MetricsError, count_columns
from histrackmap.metrics.gmap import GmapMatch, global_counts, gmap_match, gmap_records
from histrackmap.metrics.inputs import scene_inputs
from histrackmap.metrics.records import MetricRecords, records_from_arrow, records_to_arrow
from histrackmap.metrics.vector import cmap_records, map_records
from histrackmap.types import MapClass

log = logging.getLogger(__name__)

ARTIFACT_VERSION = 1
RECORDS_FILE = "records.parquet"
SUMMARY_FILE = "metrics.json"


@dataclass(frozen=True, eq=False)
class SceneMetrics:
    """A scene's match records per metric (pool these, never the APs), plus global counts."""

    dataset: str
    scene_id: str
    n_frames: int
    config: MetricsConfig
    records: dict[str, MetricRecords]
    counts: dict[str, int] = field(default_factory=dict)  # n_{gt,pred}_global_* (G-mAP)
    seconds: float = 0.0  # compute time in this process; not written to the artifact (read back as 0)
    gmap_match: GmapMatch | None = None  # whole-scene G-mAP: who matched whom (not stored by write_scene_metrics)

    def summary(self) -> dict:
        return {name: rec.summary() for name, rec in self.records.items()}


def _with_gt_track_ids(frames: pa.Table, gt_instances: pa.Table, config: MetricsConfig) -> pa.Table:
    if gt_instances.num_rows == 0 or gt_instances.column("gt_track_id").null_count == 0:
        return gt_instances
    from histrackmap.metrics.track_ids import assign_gt_track_ids  # loads scipy and PIL only when needed

    return assign_gt_track_ids(frames, gt_instances, config.roi)


def _cmap_predictions(frames: pa.Table, predictions: pa.Table, config: MetricsConfig) -> tuple[pa.Table, np.ndarray]:
    """Predictions with track ids for C-mAP and their rows in `predictions`.

    A null `track_id` marks an untracked detection: it counts for mAP, not for C-mAP. "never" scores
    the rows with an id (none: no tracks, C-mAP 0); "auto" does the same where any row has an id and
    derives ids where all are null; "always" ignores given ids. Derived ids: the predictions of score >
    `cmap_track_score_min` are tracked and only those are scored, as MapTracker's prepare_pred_tracks
    + calculate_cmap do (`track_ids.derived_prediction_track_ids`).
    """
    has_id = pc.is_valid(predictions.column("track_id")).to_numpy(zero_copy_only=False)
    derive = config.cmap_derive_track_ids == "always" or (
        config.cmap_derive_track_ids == "auto" and not has_id.any())
    if not derive:
        if has_id.all():
            return predictions, np.arange(predictions.num_rows)
        rows = np.flatnonzero(has_id)
        return predictions.take(pa.array(rows)), rows
    from histrackmap.metrics.track_ids import derived_prediction_track_ids  # loads scipy and PIL only when needed

    return derived_prediction_track_ids(frames, predictions, config.roi, config.cmap_track_score_min)


def evaluate_scene(frames: pa.Table, gt_instances: pa.Table, predictions: pa.Table,
                   global_map: pa.Table | None, config: MetricsConfig = MetricsConfig(),
                   sources: dict[str, str] | None = None) -> SceneMetrics:
    """mAP / C-mAP / G-mAP records of one scene (those in `config.metrics`).

    G-mAP needs `global_map` (the merge stage's table), except with `config.gmap_segment_frames`
    where each segment is merged from the tracked predictions; C-mAP and G-mAP need GT track ids
    (derived when null). Bad input raises `MetricsError` / `ContractError` naming table, scene and field.
    """
    started = time.perf_counter()
    sources = sources or {}
    if "gmap" in config.metrics and global_map is None and config.gmap_segment_frames == 0:
        raise MetricsError("G-mAP needs the scene's global_map table (the merge stage's output)")
    base = scene_inputs(frames, gt_instances, predictions, sources)
    records: dict[str, MetricRecords] = {}
    counts: dict[str, int] = {}
    matched: GmapMatch | None = None
    if "map" in config.metrics:
        records["map"] = map_records(base.gt, base.predictions, config)
    tracked, gt_tracked = base, gt_instances  # with GT track ids derived where C-mAP or G-mAP needs them
    if "cmap" in config.metrics or "gmap" in config.metrics:
        gt_tracked = _with_gt_track_ids(frames, gt_instances, config)
        tracked = base if gt_tracked is gt_instances else scene_inputs(frames, gt_tracked, predictions, sources)
    if "cmap" in config.metrics:
        cmap_pred, pred_rows = _cmap_predictions(frames, predictions, config)
        cmap_in = tracked if cmap_pred is predictions else scene_inputs(frames, gt_tracked, cmap_pred, sources)
        records["cmap"] = cmap_records(cmap_in.gt, cmap_in.predictions, pred_rows, config)
    if "gmap" in config.metrics and config.gmap_segment_frames > 0:
        records["gmap"], counts = _segmented_gmap(frames, gt_tracked, predictions, config, sources)
    elif "gmap" in config.metrics:
        table = global_map_spec.validate(global_map, source=sources.get("global_map"))
        matched = gmap_match(tracked, table, config)
        records["gmap"] = matched.records()
        counts = global_counts(tracked, table)
    seconds = time.perf_counter() - started
    log.debug("scene %s: %s in %.3f s", base.scene_id, ", ".join(records), seconds)
    return SceneMetrics(base.dataset, base.scene_id, base.n_frames, config, records, counts, seconds, matched)


def _segmented_gmap(frames: pa.Table, gt_instances: pa.Table, predictions: pa.Table, config: MetricsConfig,
                    sources: dict[str, str]) -> tuple[MetricRecords, dict[str, int]]:
    """G-mAP over segments of `gmap_segment_frames` frames: each segment's predictions merged anew,
    its GT rasterised alone; records and counts summed over the segments."""
    from histrackmap.merge import MergeConfig, merge_scene

    order = np.sort(frames.column("frame_index").to_numpy().astype(np.int64))
    size = config.gmap_segment_frames
    parts: list[MetricRecords] = []
    counts: dict[str, int] = {}
    for start in range(0, len(order), size):
        members = pa.array(order[start:start + size], pa.int32())
        pick = [t.filter(pc.is_in(t.column("frame_index"), value_set=members))
                for t in (frames, gt_instances, predictions)]
        segment = scene_inputs(pick[0], pick[1], pick[2], sources)
        table = merge_scene(pick[0], pick[2], MergeConfig())
        parts.append(gmap_records(segment, table, config))
        for key, value in global_counts(segment, table).items():
            counts[key] = counts.get(key, 0) + value
    return MetricRecords.concatenate(parts), counts


def scene_report_metrics(metrics: SceneMetrics) -> dict[str, float | int | None]:
    """The scene_report columns this package fills: mAP, AP_ped, ..., GmAP_bou (fractions; None
    where not computed or undefined), n_gt_<class>, n_pred_<class>."""
    row: dict[str, float | int | None] = {}
    for name, (mean_col, class_prefix) in REPORT_NAMES.items():
        records = metrics.records.get(name)
        aps = records.class_aps() if records is not None else {}
        row[mean_col] = records.mean_ap() if records is not None else None
        for c in MapClass:
            row[f"{class_prefix}_{SHORT_CLASS[int(c)]}"] = aps.get(c.label)
    for key in count_columns():
        row[key] = metrics.counts.get(key)
    return row


# ---- artifact -------------------------------------------------------------------------------

def _layout(records: dict[str, MetricRecords]) -> dict[str, list[dict]]:
    return {name: [{"thresholds": list(c.thresholds), "n_gt": c.n_gt} for c in rec.classes]
            for name, rec in records.items()}


def write_scene_metrics(metrics: SceneMetrics, folder: str | os.PathLike) -> Path:
    """Write `folder/records.parquet` and `folder/metrics.json` atomically (whole folder swapped in)."""
    folder = Path(folder)
    with atomic_folder(folder) as tmp:
        write_table(records_to_arrow(metrics.records), tmp / RECORDS_FILE)  # zstd, fsynced
        document = {
            "version": ARTIFACT_VERSION, "dataset": metrics.dataset, "scene_id": metrics.scene_id,
            "n_frames": metrics.n_frames, "config": metrics.config.to_dict(), "layout": _layout(metrics.records),
            "counts": metrics.counts, "summary": metrics.summary(),
        }  # no `seconds`: the same inputs must give the same bytes (the time goes to the caller's log)
        atomic_write_json(tmp / SUMMARY_FILE, document, indent=1)
    return folder


def read_scene_metrics(folder: str | os.PathLike) -> SceneMetrics:
    """Inverse of `write_scene_metrics`."""
    folder = Path(folder)
    summary_path, records_path = folder / SUMMARY_FILE, folder / RECORDS_FILE
    if not summary_path.exists() or not records_path.exists():
        raise FileNotFoundError(f"{folder}: not a scene_metrics folder (needs {SUMMARY_FILE} and {RECORDS_FILE})")
    document = json.loads(summary_path.read_text())
    if document.get("version") != ARTIFACT_VERSION:
        raise MetricsError(f"{summary_path}: artifact version {document.get('version')}, expected {ARTIFACT_VERSION}")
    records = records_from_arrow(pq.read_table(records_path), document["layout"])
    return SceneMetrics(document["dataset"], document["scene_id"], int(document["n_frames"]),
                        MetricsConfig.from_dict(document["config"]), records,
                        {k: int(v) for k, v in document["counts"].items()}, float(document.get("seconds", 0.0)))


# ---- pooling ----------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Summary:
    """Pooled metrics over scenes (records concatenated in scene order), and each scene's own."""

    scene_ids: tuple[str, ...]
    metrics: dict[str, MetricRecords]
    n_scenes: dict[str, int]
    per_scene: dict[str, dict]

    def mean(self, metric: str) -> float | None:
        return self.metrics[metric].mean_ap() if metric in self.metrics else None

    def to_dict(self, *, per_scene: bool = False) -> dict:
        out = {"pooled": {name: {**rec.summary(), "n_scenes": self.n_scenes[name]}
                          for name, rec in self.metrics.items()}}
        if per_scene:
            out["scenes"] = self.per_scene
        return out


def pool(metrics: list[SceneMetrics]) -> Summary:
    """Pool records over scenes: AP over scenes {a, b} equals the AP of one run over a and b."""
    if not metrics:
        raise MetricsError("pool: no scenes")
    keys = [(m.dataset, m.scene_id) for m in metrics]
    if len(set(keys)) != len(keys):
        raise MetricsError("pool: a scene appears twice")
    names = [n for n in ("map", "cmap", "gmap") if any(n in m.records for m in metrics)]
    pooled: dict[str, MetricRecords] = {}
    n_scenes: dict[str, int] = {}
    for name in names:
        parts = [m.records[name] for m in metrics if name in m.records]
        try:
            pooled[name] = MetricRecords.concatenate(parts)
        except ValueError as error:
            raise MetricsError(f"pool: {name} records of these scenes were made with different thresholds") from error
        n_scenes[name] = len(parts)
    per_scene = {m.scene_id: {**m.summary(), "n_frames": m.n_frames} for m in metrics}
    return Summary(tuple(m.scene_id for m in metrics), pooled, n_scenes, per_scene)
