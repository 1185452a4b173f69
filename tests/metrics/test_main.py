"""`python -m histrackmap.metrics`: files in, table and JSON out; bad input writes nothing."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from shapely.geometry import LineString

from histrackmap.metrics.__main__ import main


def line(x0, y0, x1, y1):  # noqa: ANN001, ANN201
    return [(x0, y0), (x1, y1)]


@pytest.fixture
def files(tables, tmp_path):  # noqa: ANN001, ANN201
    """Two scenes: 'a' (2 frames, one TP and one FP divider), 'b' (1 frame, one boundary TP)."""
    frames = pa.concat_tables([tables.frames(2, "a"), tables.frames(1, "b")])
    gt = pa.concat_tables([tables.gt([(0, 1, line(-10, 0, 10, 0), 0), (1, 1, line(-10, 0, 10, 0), 0)], "a"),
                           tables.gt([(0, 2, line(-10, 5, 10, 5), 0)], "b")])
    pred = pa.concat_tables([
        tables.pred([(0, 1, 0.9, line(-10, 0.2, 10, 0.2), 3), (1, 1, 0.95, line(-10, 8, 10, 8), 4)], "a"),
        tables.pred([(0, 2, 0.8, line(-10, 5, 10, 5), 1)], "b")])
    gmap = pa.concat_tables([tables.global_map([(0, 1, 0.9, LineString(line(-10, 0, 10, 0)))], "a"),
                             tables.global_map([(0, 2, 0.8, LineString(line(-10, 5, 10, 5)))], "b")])
    paths = {}
    for name, table in (("frames", frames), ("gt", gt), ("pred", pred), ("gmap", gmap)):
        paths[name] = tmp_path / f"{name}.parquet"
        pq.write_table(table, paths[name])
    return paths


def args(files, *extra):  # noqa: ANN001, ANN201
    return ["--frames", str(files["frames"]), "--gt", str(files["gt"]), "--pred", str(files["pred"]), *extra]


def test_all_metrics_table_and_json(files, tmp_path, capsys):
    out = tmp_path / "result.json"
    assert main(["all", *args(files, "--global-map", str(files["gmap"]), "--per-scene", "--out", str(out))]) == 0
    printed = capsys.readouterr().out
    assert "mAP (ROI 60x30, maptracker protocol), 2 scene(s)" in printed and "G-mAP" in printed
    document = json.loads(out.read_text())
    pooled = document["pooled"]
    # divider: FP (0.95) then TP (0.9) with N_gt 2 -> recall 0, .5; precision 0, .5 -> AP .25
    assert pooled["map"]["classes"]["divider"]["AP_at"] == {"0.5": 0.25, "1": 0.25, "1.5": 0.25}
    assert pooled["map"]["classes"]["boundary"]["AP"] == 1.0
    assert pooled["map"]["classes"]["ped_crossing"]["AP"] is None
    assert pooled["map"]["mean"] == pytest.approx(0.625)
    assert "   n/a" in printed and " 25.00" in printed  # percent in the table
    assert pooled["gmap"]["mean"] == 1.0 and pooled["gmap"]["n_scenes"] == 2
    assert document["scenes"]["b"]["map"]["classes"]["boundary"]["AP"] == 1.0
    assert document["n_frames"] == 3


def test_help_runs_as_module():
    result = subprocess.run([sys.executable, "-m", "histrackmap.metrics", "--help"], capture_output=True,
                            text=True, check=True)
    assert "--global-map" in result.stdout and "100x50" in result.stdout


@pytest.mark.parametrize("problem", ["roi", "gmap_missing", "scene_mismatch", "nan", "class"])
def test_bad_input_writes_nothing(files, tables, tmp_path, capsys, problem):
    out = tmp_path / "result.json"
    extra: list[str] = []
    metric = "map"
    if problem == "roi":
        extra = ["--roi", "80x40"]
    elif problem == "gmap_missing":
        metric = "gmap"
    elif problem == "scene_mismatch":
        pq.write_table(tables.pred([(0, 1, 0.9, line(-10, 0, 10, 0), 1)], "a"), files["pred"])
    elif problem == "nan":
        pq.write_table(tables.pred([(0, 1, 0.9, [(0, 0), (np.nan, 1)], 1)], "a"), files["pred"])
    elif problem == "class":
        pq.write_table(tables.pred([(0, 5, 0.9, line(-10, 0, 10, 0), 1)], "a"), files["pred"])
    assert main([metric, *args(files, *extra, "--out", str(out))]) == 2
    message = capsys.readouterr().err
    expected = {"roi": "no chamfer threshold table", "gmap_missing": "--global-map",
                "scene_mismatch": "do not match", "nan": "non-finite", "class": "unknown class id"}[problem]
    assert message.startswith("error:") and expected in message
    if problem in ("nan", "class"):
        assert "pred.parquet" in message and "row 0" in message
    assert not out.exists()
