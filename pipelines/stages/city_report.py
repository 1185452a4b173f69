"""The report stage's city part: `city_report.parquet`, one row per location (data_specs.city_report)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

import data_specs.city_report as city_report
from data_specs.common import write_table
from pipelines.cache import ArtifactRef
from pipelines.stages.common import StageFailure
from pipelines.stages.placeholders import portable

CITY_REPORT_FILE = "city_report.parquet"
_BUCKET_NAMES = {"1": "1", "2-3": "2_3", "4+": "4plus"}


def city_entry(value: Any, places: Sequence[tuple[str, str]]) -> dict[str, Any]:
    """What the report's key records of a location's city task: its artifact, or its failure."""
    if isinstance(value, ArtifactRef):
        return {"key": value.key, "digest": value.digest, "dataset": value.meta.get("dataset"),
                "location": value.meta.get("location"), "error": None}
    if isinstance(value, StageFailure):
        dataset, _, location = value.scene_id.partition("-")
        return {"key": None, "digest": None, "dataset": dataset, "location": location,
                "error": portable(value.describe(), places)}
    return {"key": None, "digest": None, "dataset": "", "location": "", "error": f"city: no result ({value!r})"}


def _row(entry: dict[str, Any], ref: ArtifactRef | None, predictor: str) -> dict[str, Any]:
    from pipelines.stages.city import read_city_metrics

    row: dict[str, Any] = {name: None for name in city_report.SCHEMA.names}
    row.update({"dataset": entry["dataset"], "location": entry["location"], "predictor": predictor,
                "n_scenes": 0, "scenes": [], "scenes_skipped": [], "error": entry["error"], "key_city": entry["key"]})
    if ref is None:
        return row
    summary = read_city_metrics(ref)
    metrics = summary["metrics"]
    everything = metrics["all"]
    row.update({"n_scenes": len(summary["scenes"]), "scenes": summary["scenes"],
                "scenes_skipped": summary["scenes_skipped"], "area_driven_km2": summary["area_driven_km2"],
                "n_dropped": summary["n_dropped"]})
    for short in ("ped", "div", "bou"):  # the city metrics carry the report names (histrackmap.city.metrics)
        for name in ("GmAP", "GMN_GAP", "n_gt", "n_pred"):
            row[f"{name}_{short}"] = everything[f"{name}_{short}"]
    row["GmAP"], row["GMN_mGAP"] = everything["GmAP"], everything["GMN_mGAP"]
    for bucket, suffix in _BUCKET_NAMES.items():
        part = metrics["by_drives"][bucket]
        row[f"GmAP_drives_{suffix}"] = part["GmAP"]
        row[f"GMN_mGAP_drives_{suffix}"] = part["GMN_mGAP"]
    return row


def write_city_report(path: Path, entries: list[dict[str, Any]], refs: list[ArtifactRef], predictor: str
                      ) -> list[dict[str, Any]]:
    by_key = {ref.key: ref for ref in refs}
    rows = [_row(entry, by_key.get(entry["key"]), predictor) for entry in entries]
    table = pa.Table.from_pylist(rows, schema=city_report.SCHEMA)
    write_table(city_report.validate(table, source=str(path)), path)
    return rows
