"""`city_report`: one row per location of a run (its city map's scores and counts).

Metrics are fractions (null where undefined), named as in scene_report (docs/metrics.md, "Report
names"): G-mAP `GmAP` and its class APs `GmAP_<class>`; GlobalMapNet's GAP `GMN_mGAP`,
`GMN_GAP_<class>`. `GmAP_drives_<bucket>` / `GMN_mGAP_drives_<bucket>` are the scores of the areas
driven by 1, 2-3 and 4+ scenes (`histrackmap.city.region.DRIVE_BUCKETS`); `n_pred_<class>` the
city map's elements and `n_gt_<class>` the city GT's, as G-mAP scored them; `seconds` the
city task's compute time (filled in the published copy, null in the artifact); `error` the
failure ("stage: message") of a location whose city could not be built (metrics null).
"""

from __future__ import annotations

import pyarrow as pa

from data_specs.common import TableLike, check_columns, check_not_null, conform, load_for_validation, with_version
from data_specs.versions import check_version

NAME = "city_report"
VERSION = 2
CHANGES = {  # what each version changed (data_specs.versions: a reader of an older file says so)
    2: "renamed G-mAP's class APs GAP_<class> -> GmAP_<class>, the element counts n_elements_<class> -> "
       "n_pred_<class>, and the drive buckets GmAP_<bucket> -> GmAP_drives_<bucket>, "
       "GMN_mGAP_<bucket> -> GMN_mGAP_drives_<bucket>",
}
BUCKETS = ("1", "2_3", "4plus")  # suffixes of the drive buckets 1, 2-3, 4+ (after "_drives_")
_F = pa.float64()

SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("location", pa.string()),
    ("predictor", pa.string()),
    ("n_scenes", pa.int32()),
    ("scenes", pa.list_(pa.string())),
    ("scenes_skipped", pa.list_(pa.string())),
    ("area_driven_km2", _F),
    ("GmAP", _F), ("GmAP_ped", _F), ("GmAP_div", _F), ("GmAP_bou", _F),
    ("GMN_mGAP", _F), ("GMN_GAP_ped", _F), ("GMN_GAP_div", _F), ("GMN_GAP_bou", _F),
    *[(f"{metric}_drives_{bucket}", _F) for bucket in BUCKETS for metric in ("GmAP", "GMN_mGAP")],
    ("n_pred_ped", pa.int32()), ("n_pred_div", pa.int32()), ("n_pred_bou", pa.int32()),
    ("n_gt_ped", pa.int32()), ("n_gt_div", pa.int32()), ("n_gt_bou", pa.int32()),
    ("n_dropped", pa.int32()),
    ("seconds", _F),
    ("key_city", pa.string()),
    ("error", pa.string()),
]), NAME, VERSION)


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    table, source = load_for_validation(table_or_path, source)
    check_version(table, NAME, VERSION, CHANGES, source)
    check_columns(table, SCHEMA, NAME, source)
    conformed = conform(table, SCHEMA)
    check_not_null(conformed, ["dataset", "location", "n_scenes"], NAME, source)
    return conformed
