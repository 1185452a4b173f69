"""The fold's state <-> its tables (data_specs.city_map): what a fold artifact stores and the next
fold step reads back, so a fold resumed from its artifact is the fold that made it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely

from data_specs import city_map as spec
from data_specs.common import ContractError, points_to_arrow, points_to_list, read_table, write_table
from data_specs.global_map import geo_metadata
from histrackmap.city.gt import CityGT, gt_from_table, gt_table_columns
from histrackmap.city.state import CityElement, CityMap, FoldedScene

_NEXT_ID = b"histrackmap.city.next_id"
_DROPPED = b"histrackmap.city.n_dropped"


def map_table(city: CityMap) -> pa.Table:
    """The city_map table of `city` (GeoParquet `geo` metadata, counters in the metadata)."""
    elements = city.elements
    geoms = np.array([e.geometry() for e in elements], dtype=object)
    table = pa.table({
        "dataset": pa.array([city.dataset] * len(elements), pa.string()),
        "location": pa.array([city.location] * len(elements), pa.string()),
        "element_id": pa.array([e.element_id for e in elements], pa.int64()),
        "class_id": pa.array([e.class_id for e in elements], pa.int8()),
        "score": pa.array([e.score for e in elements], pa.float32()),
        "n_observed": pa.array([e.n_observed for e in elements], pa.int32()),
        "n_unseen": pa.array([e.n_unseen for e in elements], pa.int32()),
        "first_scene": pa.array([e.first_scene for e in elements], pa.string()),
        "last_scene": pa.array([e.last_scene for e in elements], pa.string()),
        "scenes": pa.array([list(e.scenes) for e in elements], pa.list_(pa.string())),
        "vertex_weights": pa.array([e.weights.tolist() for e in elements], pa.list_(pa.float64())),
        "geometry": pa.array(list(shapely.to_wkb(geoms)) if len(elements) else [], pa.binary()),
    }, schema=spec.SCHEMA)
    types = sorted({"Polygon" if e.is_crossing else "LineString" for e in elements})
    bbox = None
    if len(geoms):
        bounds = shapely.bounds(geoms)
        bbox = [float(bounds[:, 0].min()), float(bounds[:, 1].min()), float(bounds[:, 2].max()), float(bounds[:, 3].max())]
    metadata = {**(table.schema.metadata or {}), **geo_metadata(city.frame, types, bbox),
                _NEXT_ID: str(city.next_id).encode(), _DROPPED: str(city.n_dropped).encode()}
    return table.replace_schema_metadata(metadata)


def scenes_table(city: CityMap) -> pa.Table:
    scenes = city.scenes
    return pa.table({
        "dataset": pa.array([city.dataset] * len(scenes), pa.string()),
        "location": pa.array([city.location] * len(scenes), pa.string()),
        "fold_index": pa.array(np.arange(len(scenes), dtype=np.int32)),
        "scene_id": pa.array([s.scene_id for s in scenes], pa.string()),
        "start_ns": pa.array([s.start_ns for s in scenes], pa.int64()),
        "n_frames": pa.array([s.n_frames for s in scenes], pa.int32()),
        "area": pa.array([shapely.to_wkb(s.area) for s in scenes], pa.binary()),
        "path": points_to_arrow([s.path for s in scenes]),
    }, schema=spec.SCENES_SCHEMA)


def write_city(city: CityMap, map_path: str | os.PathLike, scenes_path: str | os.PathLike) -> None:
    write_table(spec.validate(map_table(city), source=str(map_path)), map_path)
    write_table(spec.validate_scenes(scenes_table(city), source=str(scenes_path)), scenes_path)


def gt_table(gt: CityGT, frame: str) -> pa.Table:
    table = pa.table(gt_table_columns(gt), schema=spec.GT_SCHEMA)
    geoms = shapely.from_wkb(table.column("geometry").to_numpy(zero_copy_only=False)) if table.num_rows else []
    types = sorted({g.geom_type for g in geoms})
    bbox = None
    if len(geoms):
        bounds = shapely.bounds(geoms)
        bbox = [float(bounds[:, 0].min()), float(bounds[:, 1].min()), float(bounds[:, 2].max()), float(bounds[:, 3].max())]
    return table.replace_schema_metadata({**(table.schema.metadata or {}), **geo_metadata(frame, types, bbox),
                                          _NEXT_ID: str(gt.next_id).encode()})


def write_gt(gt: CityGT, frame: str, path: str | os.PathLike) -> None:
    write_table(spec.validate_gt(gt_table(gt, frame), source=str(path)), path)


def read_gt(path: str | os.PathLike) -> CityGT:
    table = spec.validate_gt(read_table(path), source=str(path))
    metadata = table.schema.metadata or {}
    return gt_from_table(table, int(metadata.get(_NEXT_ID, b"0")))


def read_city(map_path: str | os.PathLike, scenes_path: str | os.PathLike) -> CityMap:
    """The CityMap a fold artifact holds (both tables validated)."""
    table = spec.validate(read_table(map_path), source=str(map_path))
    scenes = spec.validate_scenes(read_table(scenes_path), source=str(scenes_path))
    import json

    metadata = table.schema.metadata or {}
    frame = json.loads(metadata[b"geo"]).get("frame", "")
    if _NEXT_ID not in metadata:
        raise ContractError(spec.NAME, str(map_path), "element_id", None, "missing histrackmap.city.next_id metadata")
    rows = table.to_pylist()
    geoms = shapely.from_wkb([r["geometry"] for r in rows]) if rows else []
    elements = []
    for row, geom in zip(rows, geoms):
        ring = geom.exterior if row["class_id"] == 0 else geom
        elements.append(CityElement(row["element_id"], row["class_id"], shapely.get_coordinates(ring),
                                    np.asarray(row["vertex_weights"], dtype=np.float64), float(row["score"]),
                                    row["n_observed"], row["n_unseen"], tuple(row["scenes"])))
    paths = points_to_list(scenes.column("path"))
    folded = [FoldedScene(r["scene_id"], r["start_ns"], r["n_frames"], shapely.from_wkb(r["area"]), path)
              for r, path in zip(scenes.select(["scene_id", "start_ns", "n_frames", "area"]).to_pylist(), paths)]
    dataset = rows[0]["dataset"] if rows else (scenes.column("dataset")[0].as_py() if scenes.num_rows else "")
    location = rows[0]["location"] if rows else (scenes.column("location")[0].as_py() if scenes.num_rows else "")
    return CityMap(dataset, location, frame, tuple(elements), tuple(folded), int(metadata[_NEXT_ID]),
                   int(metadata.get(_DROPPED, b"0")))


def empty_city(dataset: str, location: str, frame: str) -> CityMap:
    return CityMap(dataset, location, frame)


MAP_FILE = "city_map.parquet"
SCENES_FILE = "city_scenes.parquet"
GT_FILE = "city_gt.parquet"


def city_paths(folder: str | os.PathLike) -> tuple[Path, Path]:
    folder = Path(folder)
    return folder / MAP_FILE, folder / SCENES_FILE
