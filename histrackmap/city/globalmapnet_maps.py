"""GlobalMapNet's saved global maps, scored like our own (city and scene metrics).

Format (GlobalMapNet `plugin/models/globalmapnet/map_utils/map_builder.py`, `MapBuilder.save_map`:
`json.dump` of the map): `{"meta_info": {"location", "scene_name", ...}, "poses": [[x, y, z, qw,
qx, qy, qz], ...] (ego poses in the global frame, or [x, y, yaw_deg]), "map_elements":
[{"category": "ped" | "lane" | "road", "coords": [[x, y], ...], "details": {"score", ...}}]}`;
categories are its config's `id2cat = ['ped', 'lane', 'road']` (our ped_crossing, divider,
boundary); coordinates in the global frame (nuScenes map frame, AV2 city frame); a crossing is a
closed polyline. `read_globalmapnet_map` turns one file into our `global_map` table (crossings as
Polygons, ids in file order) and its driven poses; `globalmapnet_city` folds nothing: the saved
map already is the fused map, scored against the city GT with `histrackmap.city.metrics`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from numpy.typing import NDArray

from data_specs import global_map as global_map_spec
from histrackmap.city.region import driven_area
from histrackmap.city.state import CityElement, CityError, CityMap, FoldedScene
from histrackmap.merge.geoparquet import with_geo_metadata
from histrackmap.merge.scene import global_frame_name
from histrackmap.types import Roi

CATEGORIES = {"ped": 0, "lane": 1, "road": 2}


@dataclass(frozen=True, eq=False)
class GlobalMapNetMap:
    path: str
    location: str
    scene_name: str
    table: pa.Table  # data_specs.global_map, the global frame
    global_SE3_ego: NDArray[np.float64]  # (P, 4, 4) from the file's poses


def _pose_matrix(pose: list[float]) -> NDArray[np.float64]:
    from scipy.spatial.transform import Rotation

    matrix = np.eye(4)
    if len(pose) == 3:  # [x, y, yaw in degrees] (GlobalMapNet's `formalize_pose`)
        matrix[:3, :3] = Rotation.from_euler("z", pose[2], degrees=True).as_matrix()
        matrix[:2, 3] = pose[:2]
    elif len(pose) == 7:  # [x, y, z, qw, qx, qy, qz]
        matrix[:3, :3] = Rotation.from_quat([pose[4], pose[5], pose[6], pose[3]]).as_matrix()
        matrix[:3, 3] = pose[:3]
    else:
        raise ValueError(f"a pose has {len(pose)} numbers (3 or 7 expected)")
    return matrix


def read_globalmapnet_map(path: str | os.PathLike, dataset: str, *, location: str | None = None) -> GlobalMapNetMap:
    """One saved map as our global_map table; `location` given: the file must be of that location."""
    path = Path(path)
    try:
        document = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise CityError(f"{path}: not a GlobalMapNet global map JSON ({error})") from error
    meta = document.get("meta_info") or {}
    found = str(meta.get("location", ""))
    if location is not None and found != location:
        raise CityError(f"{path}: meta_info.location is {found!r}, not the city's {location!r} "
                        "(a global map of another location)")
    scene = str(meta.get("scene_name", path.stem))
    rows = []
    for k, element in enumerate(document.get("map_elements") or []):
        category = element.get("category")
        if category not in CATEGORIES:
            raise CityError(f"{path}: map_elements[{k}].category {category!r} (known: {', '.join(CATEGORIES)})")
        coords = np.asarray(element.get("coords") or [], dtype=np.float64).reshape(-1, np.shape(element["coords"])[-1])[:, :2]
        if len(coords) < 2 or not np.isfinite(coords).all():
            raise CityError(f"{path}: map_elements[{k}].coords: fewer than 2 finite points")
        cls = CATEGORIES[category]
        geometry = shapely.Polygon(coords) if cls == 0 and len(coords) >= 3 else shapely.LineString(coords)
        if cls == 0 and (not geometry.is_valid or geometry.area <= 0):
            continue  # a degenerate crossing ring: nothing to score (GlobalMapNet scores it as a line)
        score = float((element.get("details") or {}).get("score", 1.0))
        rows.append((cls, score, geometry))
    try:
        poses = np.stack([_pose_matrix(list(p)) for p in document.get("poses") or []]) if document.get("poses") \
            else np.zeros((0, 4, 4))
    except ValueError as error:
        raise CityError(f"{path}: poses: {error}") from error
    table = pa.table({
        "dataset": pa.array([dataset] * len(rows), pa.string()), "scene_id": pa.array([scene] * len(rows), pa.string()),
        "instance_id": pa.array(np.arange(len(rows), dtype=np.int64)),
        "class_id": pa.array([r[0] for r in rows], pa.int8()), "score": pa.array([r[1] for r in rows], pa.float32()),
        "n_frames": pa.array([0] * len(rows), pa.int32()), "first_frame": pa.array([0] * len(rows), pa.int32()),
        "last_frame": pa.array([0] * len(rows), pa.int32()),
        "geometry": pa.array([shapely.to_wkb(r[2]) for r in rows], pa.binary()),
    }, schema=global_map_spec.SCHEMA)
    table = with_geo_metadata(table, global_frame_name(dataset, found))
    return GlobalMapNetMap(str(path), found, scene, global_map_spec.validate(
        with_geo_metadata(table, global_frame_name(dataset, found)), source=str(path)), poses)


def globalmapnet_city(saved: GlobalMapNetMap, dataset: str, roi: Roi) -> CityMap:
    """The saved map as a CityMap (one element per map element, its poses as one driven area)."""
    geoms = shapely.from_wkb(saved.table.column("geometry").to_numpy(zero_copy_only=False))
    elements = []
    for k, (cls, score, geometry) in enumerate(zip(saved.table.column("class_id").to_pylist(),
                                                   saved.table.column("score").to_pylist(), geoms)):
        xy = shapely.get_coordinates(geometry.exterior if cls == 0 else geometry)
        elements.append(CityElement(k, cls, xy, np.ones(len(xy)), float(score), 1, 0, (saved.scene_name,)))
    area = driven_area(saved.global_SE3_ego, roi)
    scene = FoldedScene(saved.scene_name, 0, len(saved.global_SE3_ego), area, saved.global_SE3_ego[:, :2, 3])
    return CityMap(dataset, saved.location, global_frame_name(dataset, saved.location), tuple(elements), (scene,),
                   len(elements))
