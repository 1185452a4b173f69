"""The city score's kept per-element inputs (`score_inputs.ScoreInputs`) <-> Parquet, so that the next
run's score of the same city (a scene added) starts from them instead of from nothing.

Four files: `score_inputs_gt.parquet` (per GT element: its key, the crossing mask's pixel ids and box,
the FPS points, the drive counts, GAP's cut and the scenes it was cut with),
`score_inputs_pred.parquet` (per fused element: its key, the crossing mask, the drive counts),
`score_inputs_scenes.parquet` (the scenes counted, fold order) and `score_inputs_gmn.parquet` (per
line of GlobalMapNet's GT map: its pieces in the driven area and their median drive counts). What follows from the geometry alone
(polylines, samples, shapely geometries) is made again on reading. Reading gives the state that
writing saw: a score from read inputs equals a cold score bit for bit (tested).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely

from data_specs.common import read_table, write_table
from histrackmap.city.gt import GtElement, element_lines
from histrackmap.city.score_inputs import GmnEntry, GtEntry, PredEntry, ScoreInputs, samples_of
from histrackmap.city.tiles import SparseMask
from histrackmap.metrics.config import MetricsConfig
from histrackmap.types import MapClass

GT_INPUTS_FILE = "score_inputs_gt.parquet"
PRED_INPUTS_FILE = "score_inputs_pred.parquet"
SCENES_INPUTS_FILE = "score_inputs_scenes.parquet"
GMN_INPUTS_FILE = "score_inputs_gmn.parquet"
INPUT_FILES = (GT_INPUTS_FILE, PRED_INPUTS_FILE, SCENES_INPUTS_FILE, GMN_INPUTS_FILE)
_CELL = b"histrackmap.city.score_inputs.cell_m"
_POINTS = pa.list_(pa.float64())


def _flat(arrays: list[np.ndarray]) -> list[list[float]]:
    return [np.asarray(a, dtype=np.float64).ravel().tolist() for a in arrays]


def write_score_inputs(inputs: ScoreInputs, folder: str | os.PathLike) -> list[str]:
    """The three files into `folder`; returns their names."""
    folder = Path(folder)
    gt_keys, gt = list(inputs._gt), list(inputs._gt.values())
    write_table(pa.table({
        "gt_id": pa.array([k[0] for k in gt_keys], pa.int64()), "class_id": pa.array([k[1] for k in gt_keys], pa.int8()),
        "geometry": pa.array([k[2] for k in gt_keys], pa.binary()),
        "mask": pa.array([[] if e.mask is None else e.mask.ids.tolist() for e in gt], pa.list_(pa.int64())),
        "box": pa.array(_flat([e.box for e in gt]), _POINTS), "points": pa.array(_flat([e.points for e in gt]), _POINTS),
        "counts": pa.array([e.counts.tolist() for e in gt], pa.list_(pa.int64())),
        "cut_key": pa.array([None if e.cut_key is None else list(e.cut_key) for e in gt], pa.list_(pa.string())),
        "cut": pa.array([_flat(e.cut) for e in gt], pa.list_(_POINTS)),
    }).replace_schema_metadata({_CELL: repr(inputs.config.gmap_cell_m).encode()}), folder / GT_INPUTS_FILE)
    pred_keys, pred = list(inputs._pred), list(inputs._pred.values())
    write_table(pa.table({
        "element_id": pa.array([k[0] for k in pred_keys], pa.int64()),
        "class_id": pa.array([k[1] for k in pred_keys], pa.int8()),
        "xy": pa.array([k[2] for k in pred_keys], pa.binary()),
        "mask": pa.array([[] if e.mask is None else e.mask.ids.tolist() for e in pred], pa.list_(pa.int64())),
        "counts": pa.array([e.counts.tolist() for e in pred], pa.list_(pa.int64())),
    }), folder / PRED_INPUTS_FILE)
    write_table(pa.table({"scene": pa.array(list(inputs._scenes), pa.string())}), folder / SCENES_INPUTS_FILE)
    gmn_keys, gmn = list(inputs._gmn), list(inputs._gmn.values())
    write_table(pa.table({
        "class_id": pa.array([k[0] for k in gmn_keys], pa.int8()), "line": pa.array([k[1] for k in gmn_keys], pa.binary()),
        "cut_key": pa.array([None if e.cut_key is None else list(e.cut_key) for e in gmn], pa.list_(pa.string())),
        "cut": pa.array([_flat(e.cut) for e in gmn], pa.list_(_POINTS)),
        "medians": pa.array([e.medians for e in gmn], pa.list_(pa.int64())),
    }), folder / GMN_INPUTS_FILE)
    return list(INPUT_FILES)


def _xy(values: list[float]) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).reshape(-1, 2)


def read_score_inputs(folder: str | os.PathLike, config: MetricsConfig) -> ScoreInputs:
    """The inputs `write_score_inputs` wrote into `folder`, for `config` (ValueError: another grid)."""
    folder = Path(folder)
    gt_table = read_table(folder / GT_INPUTS_FILE)
    cell = float((gt_table.schema.metadata or {}).get(_CELL, b"nan"))
    if cell != config.gmap_cell_m:
        raise ValueError(f"{folder / GT_INPUTS_FILE}: made on a {cell} m grid, not the config's {config.gmap_cell_m} m")
    inputs = ScoreInputs(config)
    geoms = shapely.from_wkb(gt_table.column("geometry").to_numpy(zero_copy_only=False)) if gt_table.num_rows else []
    for row, geometry in zip(gt_table.to_pylist(), geoms):
        crossing = row["class_id"] == MapClass.PED_CROSSING
        element = GtElement(row["gt_id"], row["class_id"], geometry, ())
        mask = SparseMask(np.asarray(row["mask"], dtype=np.int64), config.gmap_cell_m) if crossing else None
        entry = GtEntry(mask, np.asarray(row["box"], dtype=np.float64), _xy(row["points"]), element_lines(element),
                        samples_of([geometry], crossing)[0], np.asarray(row["counts"], dtype=np.int64),
                        None if row["cut_key"] is None else tuple(row["cut_key"]), [_xy(c) for c in row["cut"]])
        inputs._gt[(row["gt_id"], row["class_id"], row["geometry"])] = entry
    for row in read_table(folder / PRED_INPUTS_FILE).to_pylist():
        xy = np.frombuffer(row["xy"], dtype=np.float64).reshape(-1, 2).copy()
        crossing = row["class_id"] == MapClass.PED_CROSSING
        geometry = shapely.Polygon(xy) if crossing else shapely.LineString(xy)
        mask = SparseMask(np.asarray(row["mask"], dtype=np.int64), config.gmap_cell_m) if crossing else None
        coords = shapely.get_coordinates(geometry.exterior if crossing else geometry)
        inputs._pred[(row["element_id"], row["class_id"], row["xy"], xy.shape)] = PredEntry(
            geometry, coords, mask, samples_of([geometry], crossing)[0], np.asarray(row["counts"], dtype=np.int64))
    inputs._scenes = tuple(read_table(folder / SCENES_INPUTS_FILE).column("scene").to_pylist())
    for row in read_table(folder / GMN_INPUTS_FILE).to_pylist():
        line = np.frombuffer(row["line"], dtype=np.float64).reshape(-1, 2).copy()
        inputs._gmn[(row["class_id"], row["line"], line.shape)] = GmnEntry(
            line, None if row["cut_key"] is None else tuple(row["cut_key"]), [_xy(c) for c in row["cut"]],
            list(row["medians"]))
    return inputs
