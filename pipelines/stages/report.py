"""`report` stage: every scene's outcome -> `scene_report.parquet` (one row per scene,
data_specs.scene_report), `summary.json` (metrics pooled over the scenes' match records, per
dataset and over all: never a mean of scene means) and `report.html` (histrackmap.viz.report_page:
both as one browsable page, with each scene's map from the render stage's scene_view.json).

A failed scene keeps its row, with its `error` ("stage: message") and null metrics.

The artifact depends on its inputs' content only: no time (the `seconds_*` columns stay null
here; the published copy in the output folder fills them from the manifests, see
`pipelines.outputs`), no host, and no absolute path (a dataset root or the cache folder in an
error message is written `<dataroot>` / `<cache>`), so the same inputs give the same report key
and digest on any cache. Map repairs the extractors made (`map_repairs` in each extract
artifact's meta, e.g. MapTracker's drop of a self-intersecting drivable area) are counted in
summary.json.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

import data_specs.scene_report as scene_report
from data_specs.common import write_table
from histrackmap.metrics import SceneMetrics, pool, scene_report_metrics
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.codedigest import stage_code_digest
from histrackmap.viz.report_page import write_report_page
from pipelines.stages.common import SceneRecord, StageFailure
from pipelines.stages.evaluate import read_metrics
from pipelines.stages.city_report import CITY_REPORT_FILE, city_entry, write_city_report
from pipelines.stages.city import read_city_view_text
from pipelines.stages.gap import read_gap_records
from pipelines.stages.gmn_columns import gmn_columns, pooled_gmn
from pipelines.stages.placeholders import portable
from pipelines.stages.render import read_view_text
from pipelines.toolchain import stage_toolchain

NAME = "report"
VERSION = 2
REPORT_FILE = "scene_report.parquet"
SUMMARY_FILE = "summary.json"
HTML_FILE = "report.html"


@dataclass(frozen=True)
class ReportConfig:
    predictor: str  # the report's predictor column: histrackmap, replay or simulate
    splits: tuple[tuple[str, str], ...]  # (dataset, split) of the run
    note: str = ""  # said in summary.json
    models: tuple[tuple[str, str], ...] = ()  # (dataset, sha256 of the network checkpoint that predicted it)

    def split_of(self, dataset: str) -> str:
        return dict(self.splits).get(dataset, "")


@dataclass(frozen=True)
class ReportTask:
    """The report's graph task: gets, per scene, its stages' values (refs or failures)."""

    store: ArtifactStore
    scenes: tuple[SceneRecord, ...]
    stages: tuple[str, ...]
    config: ReportConfig
    key_stages: tuple[str, ...]  # the stages whose keys a row names (`key_<stage>`: pipelines.registry's)
    roots: tuple[tuple[str, str], ...] = ()  # (dataset, root folder): written <dataroot> in error messages
    force: bool = False

    def run(self, per_scene: Sequence[Sequence[Any]], cities: Sequence[Any] = ()) -> ArtifactRef:
        """The report of the scenes' values (refs or failures: a failed scene keeps its row). Runs as
        a `pipelines.guard.GuardedTask`, which turns what it raises into the report's failure."""
        return run_report(self.store, self.scenes, self.stages, per_scene, self.config, roots=self.roots,
                          force=self.force, cities=cities, key_stages=self.key_stages)


def run_report(store: ArtifactStore, scenes: Sequence[SceneRecord], stages: Sequence[str],
               per_scene: Sequence[Sequence[Any]], config: ReportConfig, *, roots: Sequence[tuple[str, str]] = (),
               force: bool = False, cities: Sequence[Any] = (), key_stages: Sequence[str]) -> ArtifactRef:
    places = [(root, "<dataroot>") for _, root in roots] + [(str(store.root), "<cache>")]
    entries = []
    evaluated: list[ArtifactRef] = []
    rendered: list[ArtifactRef] = []
    gapped: list[ArtifactRef] = []
    for scene, values in zip(scenes, per_scene, strict=True):
        refs = {stage: v for stage, v in zip(stages, values) if isinstance(v, ArtifactRef)}
        failure = next((v for v in values if isinstance(v, StageFailure)), None)
        extract_meta = refs["extract"].meta if "extract" in refs else {}
        predict_meta = refs["predict"].meta if "predict" in refs else {}
        entries.append({
            "dataset": scene.dataset, "scene_id": scene.scene_id,
            "n_frames": int(extract_meta.get("n_frames", scene.n_frames)),
            "error": portable(failure.describe(), places) if failure is not None else None,
            # from the predict artifact's manifest, so a cached predict stage reports them too
            **{name: predict_meta.get(name, 0) if "predict" in refs else None for name in scene_report.INPUT_COLUMNS},
            "pred_skipped": dict(predict_meta.get("pred_skipped", {})),
            "keys": {stage: refs[stage].key for stage in key_stages if stage in refs},
            "map_repairs": dict(extract_meta.get("map_repairs", {})),
            "evaluate": refs["evaluate"].digest if "evaluate" in refs else None,
            "render": refs["render"].digest if "render" in refs else None,
            "gap": refs["gap"].digest if "gap" in refs else None,
        })
        if "gap" in refs:
            gapped.append(refs["gap"])
        if "evaluate" in refs:
            evaluated.append(refs["evaluate"])
        if "render" in refs:
            rendered.append(refs["render"])
    city_refs = [c for c in cities if isinstance(c, ArtifactRef)]
    city_entries = [city_entry(c, places) for c in cities]
    by_digest = {ref.digest: ref for ref in evaluated}
    views_by_digest = {ref.digest: ref for ref in rendered}
    gap_by_digest = {ref.digest: ref for ref in gapped}

    def compute(folder: Path) -> dict:
        metrics = [read_metrics(by_digest[e["evaluate"]]) if e["evaluate"] else None for e in entries]
        gaps = [read_gap_records(gap_by_digest[e["gap"]]) if e["gap"] else None for e in entries]
        rows = [_row(entry, scene_metrics, config) for entry, scene_metrics in zip(entries, metrics)]
        for row, gap in zip(rows, gaps):
            if gap is not None:
                row.update(gmn_columns(gap))
        table = pa.Table.from_pylist(rows, schema=scene_report.SCHEMA)
        write_table(scene_report.validate(table, source=REPORT_FILE), folder / REPORT_FILE)
        summary = _summary(entries, metrics, config)
        if any(g is not None for g in gaps):
            summary["pooled_gmn"] = pooled_gmn([g for g in gaps if g is not None])
        (folder / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        city_rows = write_city_report(folder / CITY_REPORT_FILE, city_entries, city_refs, config.predictor) \
            if city_entries else []
        _write_html(folder / HTML_FILE, config, summary, table.to_pylist(),
                    [views_by_digest[e["render"]] if e["render"] else None for e in entries], city_rows, city_refs)
        return {"n_scenes": len(entries), "n_failed": sum(e["error"] is not None for e in entries),
                "n_cities": len(city_entries)}

    report_config: dict[str, Any] = {"report": config, "scenes": entries}
    inputs: dict[str, Any] = {"evaluate": evaluated, "render": rendered}
    if city_entries or gapped:  # a run without city maps keeps its report key
        report_config["cities"] = city_entries
        inputs["city"] = city_refs
        inputs["gap"] = gapped
    return store.run(NAME, VERSION, config=report_config, inputs=inputs, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__),
                     compute=compute, force=force)


def _write_html(path: Path, config: ReportConfig, summary: dict[str, Any], rows: list[dict[str, Any]],
                views: list[ArtifactRef | None], city_rows: list[dict[str, Any]], city_refs: list[ArtifactRef]) -> None:
    splits = ", ".join(f"{dataset} {split}" for dataset, split in config.splits)
    by_key = {ref.key: ref for ref in city_refs}
    city_views = [read_city_view_text(by_key[r["key_city"]]) if r.get("key_city") in by_key else None for r in city_rows]
    write_report_page(path, title=f"histrackmap report: {splits} ({config.predictor})", note=config.note,
                      summary=summary, rows=rows, views=[read_view_text(v) if v is not None else None for v in views],
                      city_rows=city_rows, city_views=city_views)


def _row(entry: dict[str, Any], metrics: Any, config: ReportConfig) -> dict[str, Any]:
    row: dict[str, Any] = {name: None for name in scene_report.SCHEMA.names}
    row.update({"dataset": entry["dataset"], "split": config.split_of(entry["dataset"]),
                "scene_id": entry["scene_id"], "n_frames": entry["n_frames"], "predictor": config.predictor,
                "model_sha256": dict(config.models).get(entry["dataset"]),
                "error": entry["error"], **{name: entry[name] for name in scene_report.INPUT_COLUMNS}})
    for stage, key in entry["keys"].items():
        row[f"key_{stage}"] = key
    if metrics is not None:
        row.update(_metric_columns(metrics))
    return row


def _metric_columns(metrics: SceneMetrics) -> dict[str, Any]:
    """scene_report metric and count columns of a SceneMetrics."""
    return dict(scene_report_metrics(metrics))


def _pooled(metrics: list[SceneMetrics]) -> dict[str, Any] | None:
    return pool(metrics).to_dict()["pooled"] if metrics else None


def _repairs(entries: list[dict[str, Any]]) -> dict[str, Any]:
    """Map repairs of the extractors: totals by kind and the scenes that had any."""
    total: Counter[str] = Counter()
    for entry in entries:
        total.update(entry["map_repairs"])
    return {"total": dict(sorted(total.items())),
            "scenes": [{"dataset": e["dataset"], "scene_id": e["scene_id"], "repairs": e["map_repairs"]}
                       for e in entries if e["map_repairs"]]}


def _summary(entries: list[dict[str, Any]], metrics: list[Any], config: ReportConfig) -> dict[str, Any]:
    """Pooled over all scored scenes and per dataset (records pooled, never a mean of scene means)."""
    scored = [(e, m) for e, m in zip(entries, metrics) if m is not None]
    summary: dict[str, Any] = {
        "predictor": config.predictor, "note": config.note,
        "models": {dataset: {"sha256": sha256} for dataset, sha256 in config.models},
        "n_scenes": len(entries), "n_scored": len(scored), "n_failed": sum(e["error"] is not None for e in entries),
        "pooled": _pooled([m for _, m in scored]),
        "by_dataset": {},
    }
    for dataset in sorted({e["dataset"] for e in entries}):
        part = [m for e, m in scored if e["dataset"] == dataset]
        summary["by_dataset"][dataset] = {"split": config.split_of(dataset), "n_scored": len(part),
                                          "pooled": _pooled(part)}
    summary["inputs"] = {name: sum(e[name] or 0 for e in entries) for name in scene_report.INPUT_COLUMNS}
    by_class: dict[str, int] = {}
    for entry in entries:
        for name, count in entry["pred_skipped"].items():
            by_class[name] = by_class.get(name, 0) + int(count)
    summary["inputs"]["pred_skipped_by_class"] = dict(sorted(by_class.items()))
    summary["inputs"]["scenes_with_missing_frames"] = [
        {"dataset": e["dataset"], "scene_id": e["scene_id"], "n_frames_missing": e["n_frames_missing"],
         "n_frames": e["n_frames"]} for e in entries if e["n_frames_missing"]]
    summary["errors"] = [{"dataset": e["dataset"], "scene_id": e["scene_id"], "error": e["error"]}
                         for e in entries if e["error"] is not None]
    summary["map_repairs"] = _repairs(entries)
    return summary
