"""`city_map` and `city_scenes`: one location's fused map and the scenes folded into it.

`city_map` (GeoParquet 1.1.0, `"crs": null`, the location's frame named in the `geo` metadata, as
`global_map`): one row per fused element. `element_id` is stable across folds (never reused);
evidence: `n_observed` scenes saw it, `n_unseen` drove past without seeing it, `first_scene` /
`last_scene` / `scenes` (fold order); `vertex_weights` the drives averaged into each vertex of
`geometry` (WKB LineString, or Polygon for ped crossings: one weight per exterior vertex).
The table's `histrackmap.city.next_id` / `histrackmap.city.n_dropped` metadata carry the fold's
counters.

`city_scenes`: one row per folded scene in fold (time) order, its driven area (WKB Polygon or
MultiPolygon: the union of its frames' ROI boxes) and its path (the frames' local origins).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from data_specs.common import (
    POINT_TYPE, ContractError, TableLike, check_class_geometry, check_class_ids, check_columns, check_not_null,
    check_rows, conform, conform_map_table, load_for_validation, with_version,
)

NAME = "city_map"
SCENES_NAME = "city_scenes"
VERSION = 1

SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("location", pa.string()),
    ("element_id", pa.int64()),
    ("class_id", pa.int8()),
    ("score", pa.float32()),
    ("n_observed", pa.int32()),
    ("n_unseen", pa.int32()),
    ("first_scene", pa.string()),
    ("last_scene", pa.string()),
    ("scenes", pa.list_(pa.string())),
    ("vertex_weights", pa.list_(pa.float64())),
    ("geometry", pa.binary()),
]), NAME, VERSION)

SCENES_SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("location", pa.string()),
    ("fold_index", pa.int32()),
    ("scene_id", pa.string()),
    ("start_ns", pa.int64()),
    ("n_frames", pa.int32()),
    ("area", pa.binary()),  # WKB Polygon / MultiPolygon, the location's frame
    ("path", POINT_TYPE),  # the frames' local origins in the location frame, in time order
]), SCENES_NAME, VERSION)

GT_NAME = "city_gt"
GT_SCHEMA = with_version(pa.schema([
    ("dataset", pa.string()),
    ("location", pa.string()),
    ("gt_id", pa.int64()),
    ("class_id", pa.int8()),
    ("n_scenes", pa.int32()),  # scenes whose GT saw the element
    ("scenes", pa.list_(pa.string())),
    ("geometry", pa.binary()),  # WKB (Multi)LineString, or (Multi)Polygon for ped crossings
]), GT_NAME, VERSION)


def validate(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    """Columns, `geo` metadata, WKB of the class's type, ids unique, evidence consistent."""
    import shapely

    conformed, source = conform_map_table(table_or_path, SCHEMA, NAME, source,  # the checks global_map's share
                                          keep=lambda key: not key.startswith(b"histrackmap.city_map"))
    ids = conformed.column("element_id").to_numpy()
    _, first = np.unique(ids, return_index=True)
    duplicate = np.ones(len(ids), dtype=bool)
    duplicate[first] = False
    check_rows(conformed, "element_id", NAME, source, duplicate, "element_id repeated")
    n_scenes = pc.list_value_length(conformed.column("scenes")).to_numpy(zero_copy_only=False)
    observed = conformed.column("n_observed").to_numpy()
    check_rows(conformed, "n_observed", NAME, source, (observed < 1) | (observed != n_scenes),
               "n_observed must be >= 1 and equal the number of scenes listed")
    geoms, kind = check_class_geometry(conformed, NAME, source)
    n_vertices = np.array([len(shapely.get_coordinates(g.exterior if k == 3 else g)) for g, k in zip(geoms, kind)],
                          dtype=np.int64)
    n_weights = pc.list_value_length(conformed.column("vertex_weights")).to_numpy(zero_copy_only=False)
    check_rows(conformed, "vertex_weights", NAME, source, n_weights != n_vertices,
               "one weight per geometry vertex expected")
    return conformed


def validate_scenes(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    import shapely

    table, source = load_for_validation(table_or_path, source)
    check_columns(table, SCENES_SCHEMA, SCENES_NAME, source)
    conformed = conform(table, SCENES_SCHEMA)
    check_not_null(conformed, SCENES_SCHEMA.names, SCENES_NAME, source)
    order = conformed.column("fold_index").to_numpy()
    check_rows(conformed, "fold_index", SCENES_NAME, source, order != np.arange(len(order)),
               "fold_index must run 0, 1, 2, ...")
    try:
        shapely.from_wkb(conformed.column("area").to_numpy(zero_copy_only=False), on_invalid="raise")
    except Exception as error:  # shapely raises GEOSException subclasses
        raise ContractError(SCENES_NAME, source, "area", None, f"invalid WKB ({error})") from error
    return conformed


def validate_gt(table_or_path: TableLike, *, source: str | None = None) -> pa.Table:
    import shapely

    table, source = load_for_validation(table_or_path, source)
    check_columns(table, GT_SCHEMA, GT_NAME, source)
    conformed = conform(table, GT_SCHEMA)
    conformed = conformed.replace_schema_metadata({**(conformed.schema.metadata or {}),
                                                   **{k: v for k, v in (table.schema.metadata or {}).items()
                                                      if k == b"geo" or k.startswith(b"histrackmap.city.")}})
    check_not_null(conformed, GT_SCHEMA.names, GT_NAME, source)
    check_class_ids(conformed, GT_NAME, source)
    try:
        geoms = shapely.from_wkb(conformed.column("geometry").to_numpy(zero_copy_only=False), on_invalid="raise")
    except Exception as error:  # shapely raises GEOSException subclasses
        raise ContractError(GT_NAME, source, "geometry", None, f"invalid WKB ({error})") from error
    kind = shapely.get_type_id(geoms) if len(geoms) else np.zeros(0, dtype=int)
    class_id = conformed.column("class_id").to_numpy()
    polygonal = np.isin(kind, (3, 6))
    check_rows(conformed, "geometry", GT_NAME, source, polygonal != (class_id == 0),
               "geometry type does not match class ((Multi)Polygon for ped crossings, (Multi)LineString otherwise)")
    return conformed
