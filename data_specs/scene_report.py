"""`scene_report`: one row per scene of a run (docs/metrics.md, "Report names").

Metrics are fractions (null where undefined): mAP `mAP`, `AP_<class>`; C-mAP `CmAP`, `CAP_<class>`;
G-mAP `GmAP`, `GmAP_<class>` (G-mAP's class APs; never `GAP_<class>`, which would read as
GlobalMapNet's metric); `n_gt_<class>` / `n_pred_<class>`: the scene's global GT instances and
global-map elements that G-mAP scored. Class suffixes: `ped`, `div`, `bou`.

Beyond those: `n_frames_missing` (frames of the scene that a replayed file lacks:
scored with no predictions) and `n_pred_skipped` (vectors of classes we do not score, e.g. MapTRv2
centerlines), both from the predict stage's manifest; `GMN_mGAP`, `GMN_GAP_<class>`: GlobalMapNet's
GAP of the scene's global map (the gap stage; null when the run builds no city maps); 0 for predictors that see every frame;
`model_sha256`: the digest of the network checkpoint (weights + sidecar) that predicted the scene,
null for predictors that are not a network.
"""

from __future__ import annotations

import pyarrow as pa

from data_specs.common import TableLike, check_columns, check_not_null, conform, load_for_validation, with_version
from data_specs.versions import check_version

NAME = "scene_report"
VERSION = 4
CHANGES = {  # what each version changed (data_specs.versions: a reader of an older file says so)
    2: "added n_frames_missing, n_pred_skipped, model_sha256",
    3: "added GMN_mGAP, GMN_GAP_<class> (GlobalMapNet's GAP)",
    4: "renamed G-mAP's class APs GAP_<class> -> GmAP_<class>, and the counts n_gt_global_<class> -> "
       "n_gt_<class>, n_pred_global_<class> -> n_pred_<class>",
}

METRIC_COLUMNS = (
    "mAP", "AP_ped", "AP_div", "AP_bou",
    "CmAP", "CAP_ped", "CAP_div", "CAP_bou",
    "GmAP", "GmAP_ped", "GmAP_div", "GmAP_bou",
)
GMN_COLUMNS = ("GMN_mGAP", "GMN_GAP_ped", "GMN_GAP_div", "GMN_GAP_bou")  # GlobalMapNet's GAP; null: no city maps
COUNT_COLUMNS = tuple(f"n_{kind}_{cls}" for kind in ("gt", "pred") for cls in ("ped", "div", "bou"))
SECONDS_COLUMNS = tuple(f"seconds_{stage}" for stage in ("extract", "predict", "merge", "evaluate"))
INPUT_COLUMNS = ("n_frames_missing", "n_pred_skipped")
KEY_COLUMNS = tuple(f"key_{stage}" for stage in ("extract", "gt_tracks", "predict", "merge", "evaluate"))

SCHEMA = with_version(pa.schema(
    [("dataset", pa.string()), ("split", pa.string()), ("scene_id", pa.string()), ("n_frames", pa.int32()),
     ("predictor", pa.string()), pa.field("model_sha256", pa.string(), nullable=True)]
    + [pa.field(name, pa.float64(), nullable=True) for name in METRIC_COLUMNS]  # fractions; null: no GT
    + [pa.field(name, pa.float64(), nullable=True) for name in GMN_COLUMNS]
    + [pa.field(name, pa.int32(), nullable=True) for name in COUNT_COLUMNS]
    + [pa.field(name, pa.int32(), nullable=True) for name in INPUT_COLUMNS]  # null: the predict stage failed
    + [pa.field(name, pa.float64(), nullable=True) for name in SECONDS_COLUMNS]
    + [pa.field("error", pa.string(), nullable=True)]  # "stage: message" of a failed scene
    + [pa.field(name, pa.string(), nullable=True) for name in KEY_COLUMNS]
), NAME, VERSION)


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    table, source = load_for_validation(table_or_path, source)
    check_version(table, NAME, VERSION, CHANGES, source)
    check_columns(table, SCHEMA, NAME, source)
    table = conform(table, SCHEMA)
    check_not_null(table, ["dataset", "scene_id", "predictor"], NAME, source)
    return table


def empty() -> pa.Table:
    return SCHEMA.empty_table()
