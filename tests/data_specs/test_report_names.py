"""Report names that mean one thing (docs/metrics.md, "Report names"): G-mAP's class APs are never
called GAP, GlobalMapNet's GAP is always `GMN_*`, one class-suffix style and one count naming in
scene_report, city_report, summary.json and report.html; a reader handed an older report says what
changed."""

from __future__ import annotations

import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import data_specs.city_report as city_spec
import data_specs.scene_report as scene_spec
from data_specs.common import ContractError, with_version
from histrackmap.metrics.config import REPORT_NAMES, count_columns
from histrackmap.metrics.gap import gap_records
from histrackmap.viz.report_page import report_page
from pipelines.stages.gmn_columns import gmn_columns, pooled_gmn

SHORT = ("ped", "div", "bou")
LONG = ("ped_crossing", "divider", "boundary")


def _metric_names(names: list[str]) -> list[str]:
    return [n for n in names if "AP" in n]


@pytest.mark.parametrize("spec", [scene_spec, city_spec], ids=["scene_report", "city_report"])
def test_gap_only_names_globalmapnets_metric_and_suffixes_are_short(spec):
    names = spec.SCHEMA.names
    assert [n for n in names if "GAP" in n and not n.startswith("GMN_")] == []
    for short in SHORT:  # G-mAP's class AP, GlobalMapNet's class GAP, the two counts
        assert {f"GmAP_{short}", f"GMN_GAP_{short}", f"n_gt_{short}", f"n_pred_{short}"} <= set(names)
    assert [n for n in names if any(label in n for label in LONG)] == []
    assert [n for n in names if n.startswith("n_") and "global" in n or n.startswith("n_elements")] == []


def test_scene_and_city_report_share_every_metric_and_count_name():
    city, scene = set(city_spec.SCHEMA.names), set(scene_spec.SCHEMA.names)
    shared = {"GmAP", "GMN_mGAP", *(f"{m}_{s}" for m in ("GmAP", "GMN_GAP", "n_gt", "n_pred") for s in SHORT)}
    assert shared <= city and shared <= scene
    # the city's drive buckets say so, and cannot be read as a class suffix
    buckets = sorted(n for n in city if re.fullmatch(r"(GmAP|GMN_mGAP)_\w+", n) and n.split("_")[-1] not in SHORT)
    assert buckets == sorted(f"{m}_drives_{b}" for m in ("GmAP", "GMN_mGAP") for b in ("1", "2_3", "4plus"))


def test_the_metrics_package_fills_the_columns_the_contract_names():
    filled = [f"{mean}" for mean, _ in REPORT_NAMES.values()]
    filled += [f"{prefix}_{s}" for _, prefix in REPORT_NAMES.values() for s in SHORT]
    assert tuple(filled[:3]) == ("mAP", "CmAP", "GmAP")
    assert sorted(filled) == sorted(scene_spec.METRIC_COLUMNS)
    assert count_columns() == scene_spec.COUNT_COLUMNS


def _line(x0: float, x1: float, y: float = 0.0) -> np.ndarray:
    return np.array([[x0, y], [x1, y]], dtype=np.float64)


def test_pooled_gmn_uses_the_report_names_and_pools_records():
    """Scene a: every class's GT predicted exactly (score 0.9); scene b: one GT per class, nothing
    predicted. Pooled: recall 1/2 at precision 1 -> AP 0.5 per class, mGAP 0.5; scene a alone 1.0."""
    thresholds = (0.5, 1.0, 1.5)
    scene_a = [gap_records([_line(0, 10)], np.array([0.9]), [_line(0, 10)], thresholds) for _ in SHORT]
    scene_b = [gap_records([], np.zeros(0), [_line(0, 10, 50.0)], thresholds) for _ in SHORT]
    assert gmn_columns(scene_a) == {"GMN_mGAP": 1.0, "GMN_GAP_ped": 1.0, "GMN_GAP_div": 1.0, "GMN_GAP_bou": 1.0}
    pooled = pooled_gmn([scene_a, scene_b])
    assert pooled["GMN_mGAP"] == pytest.approx(0.5)
    for short in SHORT:
        assert pooled[f"GMN_GAP_{short}"] == pytest.approx(0.5)
        assert (pooled[f"n_gt_{short}"], pooled[f"n_pred_{short}"]) == (2, 1)
        assert pooled[f"AP_at_{short}"] == pytest.approx({"0.5": 0.5, "1": 0.5, "1.5": 0.5})
    assert [k for k in pooled if "GAP" in k and not k.startswith("GMN_")] == []
    assert [k for k in pooled if any(label in k for label in LONG)] == []


def test_report_page_labels_gmap_class_aps_as_gmap_and_gap_as_globalmapnets():
    row = {name: None for name in scene_spec.SCHEMA.names}
    row.update({"dataset": "nuscenes", "scene_id": "scene-1", "n_frames": 3, "GmAP": 0.5, "GmAP_div": 0.25,
                "GMN_mGAP": 0.75, "n_gt_div": 7})
    summary = {"n_scenes": 1, "n_scored": 1, "pooled": None,
               "pooled_gmn": {"GMN_mGAP": 0.125, "GMN_GAP_ped": 0.5, "GMN_GAP_div": 0.0625, "GMN_GAP_bou": None}}
    page = report_page(title="t", note="", summary=summary, rows=[row], views=[None])
    head = re.search(r'<table id="scenes"><thead>(.*?)</thead>', page).group(1)
    labels = re.findall(r"<th[^>]*>(.*?)</th>", head)
    assert "G-mAP div" in labels and "GlobalMapNet GAP" in labels
    assert [label for label in labels if "GAP" in label and "GlobalMapNet" not in label] == []
    body = re.search(r'<tbody><tr data-view="0".*?</tr>', page).group(0)
    cells = re.findall(r"<td[^>]*>(.*?)</td>", body)
    assert cells[labels.index("G-mAP div")] == "25.0" and cells[labels.index("GlobalMapNet GAP")] == "75.0"
    assert cells[labels.index("GT div")] == "7"
    gmn = re.search(r'<p id="gmn">(.*?)</p>', page).group(1)
    assert "GlobalMapNet GAP" in gmn and "<b>12.5</b>" in gmn and "divider <b>6.2</b>" in gmn


def _old_file(tmp_path, spec, version: int, renames: dict[str, str]):
    """A file as a writer of `version` left it: today's schema with the old names, no rows."""
    fields = [pa.field(renames.get(f.name, f.name), f.type, nullable=f.nullable) for f in spec.SCHEMA]
    schema = with_version(pa.schema(fields), spec.NAME, version)
    path = tmp_path / f"{spec.NAME}-v{version}.parquet"
    pq.write_table(schema.empty_table(), path)
    return path


def test_a_version_3_scene_report_is_refused_naming_the_renames(tmp_path):
    renames = {f"GmAP_{s}": f"GAP_{s}" for s in SHORT}
    renames |= {f"n_{k}_{s}": f"n_{k}_global_{s}" for k in ("gt", "pred") for s in SHORT}
    path = _old_file(tmp_path, scene_spec, 3, renames)
    with pytest.raises(ContractError, match=r"written with version 3, this reader reads version 4 \(version 4: "
                                            r"renamed G-mAP's class APs GAP_<class> -> GmAP_<class>.*"
                                            r"n_gt_global_<class> -> n_gt_<class>") as caught:
        scene_spec.validate(path)
    assert caught.value.source == str(path)


def test_a_version_1_city_report_is_refused_naming_the_renames(tmp_path):
    path = _old_file(tmp_path, city_spec, 1, {f"GmAP_{s}": f"GAP_{s}" for s in SHORT})
    with pytest.raises(ContractError, match=r"version 1, this reader reads version 2 .*GAP_<class> -> GmAP_<class>"
                                            r".*n_elements_<class> -> n_pred_<class>.*GmAP_drives_<bucket>"):
        city_spec.validate(path)


def test_a_newer_report_is_refused_and_todays_passes(tmp_path):
    newer = _old_file(tmp_path, scene_spec, scene_spec.VERSION + 1, {})
    with pytest.raises(ContractError, match="newer than this reader's version 4"):
        scene_spec.validate(newer)
    today = _old_file(tmp_path, scene_spec, scene_spec.VERSION, {})
    assert scene_spec.validate(today).num_rows == 0


def test_docs_list_the_scene_report_columns_the_contract_has():
    """docs/metrics.md, "scene_report columns", expanded (`AP_{ped,div,bou}`), is the schema in order."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs/metrics.md").read_text()
    listed = text.split("## scene_report columns")[1].split("`")[1]
    names = []
    for item in (part.strip() for part in re.split(r",\s*(?![^{]*\})", listed)):
        match = re.fullmatch(r"(\w*)\{([\w,]+)\}(\w*)", item)
        names += [f"{match[1]}{x}{match[3]}" for x in match[2].split(",")] if match else [item]
    assert names == scene_spec.SCHEMA.names
