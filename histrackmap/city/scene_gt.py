"""A scene's ground truth for the city stages, both protocols, in one place.

- Paper protocol (G-mAP, the city GT join): the scene's GT tracks, each the union of its per-frame
  observations in the location's frame (`histrackmap.city.gt.scene_gt_tracks`).
- GlobalMapNet's protocol (GAP, the `GMN_*` columns): the location's GT map as its builders make it
  (`gmn_gt`, `gmn_gt_av2`): its elements that meet the scene's driven area (ego poses,
  `region.driven_area`), uncut, with their index in that map; a city's GMN GT is the union over
  its scenes (by index: nuScenes' scenes of a location read one map), and for AV2, where each log
  has its own map, the builder run over the union of the logs' records (`gmn_sources`).
The `gap` stage writes both per scene; the city fold carries the GMN union; the city score cuts
it to the union of the scenes' driven areas, as GlobalMapNet's `scene_eval.py` cuts a map's GT.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely

from data_specs.common import read_table, write_table
from histrackmap.city.gmn_gt import GmnMap, nuscenes_gmn_map
from histrackmap.city.gmn_gt_av2 import Av2Sources, av2_gmn_map

GMN_GT_SCHEMA = pa.schema([("gmn_index", pa.int64()), ("class_id", pa.int8()), ("geometry", pa.binary())])
SOURCES_SCHEMA = pa.schema([("kind", pa.int8()), ("record_id", pa.int64()), ("xyz", pa.list_(pa.float64()))])
SOURCE_KINDS = ("dividers", "crossings", "drivable")


def map_file(dataset: str, location: str, files: tuple[str, ...]) -> str:
    """The scene's vector map file, relative to the dataset root."""
    if dataset == "nuscenes":
        return f"maps/expansion/{location}.json"
    found = [f for f in files if "/map/log_map_archive_" in f and f.endswith(".json")]
    if not found:
        raise ValueError(f"{dataset} scene: no log_map_archive_*.json among its files {list(files)}")
    return found[0]


@functools.lru_cache(maxsize=8)
def _cached_map(dataset: str, path: str, location: str, size: int, mtime_ns: int) -> tuple[GmnMap, Av2Sources | None]:
    del size, mtime_ns  # part of the key only: a changed file is read again
    if dataset == "nuscenes":
        return nuscenes_gmn_map(Path(path).parents[2], location), None
    sources = Av2Sources.from_log_map(path)
    return av2_gmn_map(sources), sources


def load_gmn_map(dataset: str, root: Path, relative: str, location: str) -> tuple[GmnMap, Av2Sources | None]:
    """The map's GMN GT (and, for AV2, the records it was built from), read once per process."""
    path = (Path(root) / relative).resolve()
    stat = path.stat()
    return _cached_map(dataset, str(path), location, stat.st_size, stat.st_mtime_ns)


def gmn_table(gmn_map: GmnMap, indices: np.ndarray) -> pa.Table:
    lines = np.array([shapely.linestrings(gmn_map.lines[k]) for k in indices], dtype=object)
    return pa.table({"gmn_index": pa.array(np.asarray(indices, dtype=np.int64)),
                     "class_id": pa.array(gmn_map.class_ids[indices].astype(np.int8)),
                     "geometry": pa.array(list(shapely.to_wkb(lines)) if len(lines) else [], pa.binary())},
                    schema=GMN_GT_SCHEMA)


def gmn_from_table(table: pa.Table) -> tuple[np.ndarray, GmnMap]:
    """(indices, elements) of a `gmn_table`, in index order."""
    order = np.argsort(table.column("gmn_index").to_numpy(), kind="stable")
    geometries = shapely.from_wkb(table.column("geometry").to_pylist()) if table.num_rows else []
    lines = tuple(shapely.get_coordinates(geometries[k]) for k in order)
    return (table.column("gmn_index").to_numpy()[order],
            GmnMap(table.column("class_id").to_numpy().astype(np.int64)[order], lines))


def union_by_index(tables: list[pa.Table]) -> pa.Table:
    """The elements of several scenes' `gmn_table`s of one map, each index once, in index order."""
    table = pa.concat_tables(tables) if tables else GMN_GT_SCHEMA.empty_table()
    index = table.column("gmn_index").to_numpy()
    _, first = np.unique(index, return_index=True)
    return table.take(pa.array(first))


def sources_table(sources: Av2Sources) -> pa.Table:
    rows = [(k, key, xyz.reshape(-1)) for k, kind in enumerate(SOURCE_KINDS) for key, xyz in getattr(sources, kind)]
    return pa.table({"kind": pa.array([r[0] for r in rows], pa.int8()),
                     "record_id": pa.array([r[1] for r in rows], pa.int64()),
                     "xyz": pa.array([r[2] for r in rows], pa.list_(pa.float64()))}, schema=SOURCES_SCHEMA)


def sources_from_table(table: pa.Table) -> Av2Sources:
    kinds = table.column("kind").to_numpy()
    ids = table.column("record_id").to_numpy()
    xyz = [np.asarray(v, dtype=np.float64).reshape(-1, 3) for v in table.column("xyz").to_pylist()]
    parts = {kind: tuple((int(ids[r]), xyz[r]) for r in np.flatnonzero(kinds == k)) for k, kind in enumerate(SOURCE_KINDS)}
    return Av2Sources(**parts)


def fold_gmn(previous: tuple[pa.Table, pa.Table] | None, scene: tuple[pa.Table, pa.Table]
             ) -> tuple[pa.Table, pa.Table]:
    """(elements, sources) of a city after one more scene: elements by index (`union_by_index`),
    AV2 sources by record (`Av2Sources.union`, the earlier logs' first)."""
    if previous is None:
        return scene
    elements = union_by_index([previous[0], scene[0]])
    if scene[1].num_rows == 0:
        return elements, previous[1]
    if previous[1].num_rows == 0:
        return elements, scene[1]
    return elements, sources_table(Av2Sources.union([sources_from_table(previous[1]), sources_from_table(scene[1])]))


def city_gmn_map(elements: pa.Table, sources: pa.Table) -> GmnMap:
    """A city's GMN GT: the AV2 builder over its logs' records where it has them, else (nuScenes)
    the union of its scenes' elements of the location's map."""
    if sources.num_rows:
        return av2_gmn_map(sources_from_table(sources))
    return gmn_from_table(elements)[1]


CITY_GMN_FILES = ("gmn_gt.parquet", "gmn_sources.parquet")


def write_city_gmn(tables: tuple[pa.Table, pa.Table], folder: Path | str) -> None:
    """A fold step's GMN GT union (elements, sources) into its artifact folder."""
    for table, name in zip(tables, CITY_GMN_FILES):
        write_table(table, Path(folder) / name)


def read_city_gmn(folder: Path | str) -> tuple[pa.Table, pa.Table]:
    elements, sources = (read_table(Path(folder) / name) for name in CITY_GMN_FILES)
    return elements, sources
