"""A scored city map's files: what a user opens (QGIS, a browser, a basemap).

  city_map.parquet        the fused map (GeoParquet, the location's frame), evidence per element
  city_gt.parquet         the city GT it was scored against (GeoParquet, same frame)
  city_scenes.parquet     the folded scenes: driven areas and paths
  city_map.gpkg           GeoPackage: layers city_map, city_gt, scene_areas (local frame) and, for
                          AV2, city_map_wgs84 (EPSG:4326)
  city_map_wgs84.parquet  AV2 only: the fused map in longitude / latitude (GeoParquet, default
                          OGC:CRS84), from av2's UTM conversion
  city_map.png            the picture (drawn by the `render` given: histrackmap.viz.city_png)
  city_metrics.json       city G-mAP and GAP, all and by drive count, with element counts
  city_view.json          the compact view the report page's city panel draws
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely

from data_specs.common import write_table
from data_specs.global_map import GEOPARQUET_VERSION
from histrackmap.city.gpkg import WGS84_SRS_ID, Layer, write_geopackage
from histrackmap.city.gt import CityGT
from histrackmap.city.state import CityMap
from histrackmap.city.table import GT_FILE, MAP_FILE, SCENES_FILE, map_table, write_city, write_gt
from histrackmap.city.wgs84 import geometry_to_wgs84
from histrackmap.fileio import atomic_write_json

GPKG_FILE = "city_map.gpkg"
WGS84_FILE = "city_map_wgs84.parquet"
PNG_FILE = "city_map.png"
METRICS_FILE = "city_metrics.json"
VIEW_FILE = "city_view.json"


def _wgs84_table(city: CityMap) -> pa.Table:
    table = map_table(city).drop_columns(["vertex_weights"])
    geoms = [geometry_to_wgs84(e.geometry(), city.location) for e in city.elements]
    table = table.set_column(table.schema.get_field_index("geometry"), "geometry",
                             pa.array([shapely.to_wkb(g) for g in geoms], pa.binary()))
    bounds = shapely.bounds(np.array(geoms, dtype=object)) if geoms else None
    column = {"encoding": "WKB", "geometry_types": sorted({g.geom_type for g in geoms})}  # no "crs": OGC:CRS84
    if bounds is not None:
        column["bbox"] = [float(bounds[:, 0].min()), float(bounds[:, 1].min()), float(bounds[:, 2].max()),
                          float(bounds[:, 3].max())]
    geo = {"version": GEOPARQUET_VERSION, "primary_column": "geometry", "columns": {"geometry": column}}
    metadata = {k: v for k, v in (table.schema.metadata or {}).items() if k != b"geo"}
    return table.replace_schema_metadata({**metadata, b"geo": json.dumps(geo).encode()})


def _layers(city: CityMap, gt: CityGT) -> list[Layer]:
    elements = city.elements
    evidence = {
        "element_id": [e.element_id for e in elements], "class_id": [e.class_id for e in elements],
        "score": [float(e.score) for e in elements], "n_observed": [e.n_observed for e in elements],
        "n_unseen": [e.n_unseen for e in elements], "first_scene": [e.first_scene for e in elements],
        "last_scene": [e.last_scene for e in elements], "scenes": [",".join(e.scenes) for e in elements],
    }
    layers = [
        Layer("city_map", [e.geometry() for e in elements], evidence, description="fused city map"),
        Layer("city_gt", [e.geometry for e in gt.elements],
              {"gt_id": [e.gt_id for e in gt.elements], "class_id": [e.class_id for e in gt.elements],
               "n_scenes": [len(e.scenes) for e in gt.elements]}, description="city ground truth"),
        Layer("scene_areas", [s.area for s in city.scenes],
              {"scene_id": [s.scene_id for s in city.scenes], "fold_index": list(range(len(city.scenes)))},
              description="the area each scene drove"),
    ]
    if city.dataset == "av2":
        layers.append(Layer("city_map_wgs84", [geometry_to_wgs84(e.geometry(), city.location) for e in elements],
                            evidence, srs_id=WGS84_SRS_ID, description="fused city map, WGS84"))
    return layers


def _view(city: CityMap, gt: CityGT) -> dict:
    """Compact JSON for the report's city panel: coordinates in decimetres from an origin; an
    element's observing scenes `sc` as indices into `paths` (fold order), a path's `f` frames."""
    everything = [e.geometry() for e in city.elements] + [s.area for s in city.scenes]
    origin = shapely.bounds(shapely.union_all(np.array(everything, dtype=object)))[:2] if everything else np.zeros(2)

    def enc(xy: np.ndarray) -> list[int]:
        return np.round((np.asarray(xy)[:, :2] - origin) * 10).astype(np.int64).ravel().tolist()

    fold_index = {s.scene_id: k for k, s in enumerate(city.scenes)}
    return {
        "location": city.location, "dataset": city.dataset, "origin": [float(origin[0]), float(origin[1])],
        "elements": [{"id": e.element_id, "c": e.class_id, "n": e.n_observed, "u": e.n_unseen, "s": round(e.score, 3),
                      "sc": [fold_index[s] for s in e.scenes if s in fold_index], "p": enc(e.xy)}
                     for e in city.elements],
        "gt": [{"c": e.class_id, "p": enc(shapely.get_coordinates(part.exterior if e.class_id == 0 else part))}
               for e in gt.elements for part in shapely.get_parts(e.geometry)],
        "paths": [{"scene": s.scene_id, "f": s.n_frames, "p": enc(s.path)} for s in city.scenes],
    }


def write_city_outputs(city: CityMap, gt: CityGT, metrics: dict, folder: str | Path, *,
                       render: Callable[..., object] | None = None) -> list[str]:
    """Write every file above into `folder`; returns their names. `render(city, gt, path, title=...)`
    draws the PNG (the city stage passes `histrackmap.viz.city_png.render_city`, so that city/ does
    not import viz/, which draws city/'s objects); None: no PNG."""
    folder = Path(folder)
    write_city(city, folder / MAP_FILE, folder / SCENES_FILE)
    write_gt(gt, city.frame, folder / GT_FILE)
    write_geopackage(folder / GPKG_FILE, _layers(city, gt), local_frame=city.frame)
    names = [MAP_FILE, SCENES_FILE, GT_FILE, GPKG_FILE]
    if city.dataset == "av2":
        write_table(_wgs84_table(city), folder / WGS84_FILE)
        names.append(WGS84_FILE)
    if render is not None:
        render(city, gt, folder / PNG_FILE, title=f"{city.dataset} {city.location}")
        names.append(PNG_FILE)
    atomic_write_json(folder / METRICS_FILE, metrics, indent=2)
    atomic_write_json(folder / VIEW_FILE, _view(city, gt), separators=(",", ":"))
    return names + [METRICS_FILE, VIEW_FILE]
