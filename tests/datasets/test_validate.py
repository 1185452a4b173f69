"""Bad source-map geometry is refused with file, element id and field; the reference converter's
repairs (MapTracker's, the devkit's) are kept, counted, and equal to deleting the element.

AV2: copies of the shared log with one value of its map JSON changed. nuScenes: the straight-road
dataroot (one 4-lane road segment rectangle, lanes, dividers, one crossing) with one record changed.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from histrackmap.datasets import av2
from histrackmap.datasets import nuscenes as nusc_extract
from histrackmap.datasets.base import DatasetError
from histrackmap.datasets.validate import AV2_DRIVABLE_AREA_DROPPED, AV2_LANE_POLYGON_SKIPPED

LOG_ID = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
BOWTIE_AREA = "1414238"  # swapping its vertices 1 and 2 makes it self-intersect (checked below); ~29 m from the
# drive at its nearest, inside some frames' ROI but not under the ego (deleting the area under the ego is refused
# by the pose check: the poses would lie off the map's drivable area)


def copy_log(av2_dataroot: Path, root: Path) -> Path:
    source = av2_dataroot / "sensor" / "val" / LOG_ID
    target = root / "sensor" / "val" / LOG_ID
    shutil.copytree(source, target)
    for path in [target, *target.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)  # the shared data is read-only
    return target


def edit_json(folder: Path, pattern: str, change) -> Path:  # noqa: ANN001 - callable on the JSON document
    """Apply `change` to the one JSON file matching `pattern` in `folder`; returns its path."""
    (path,) = folder.glob(pattern)
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    return path


def edit_map(log_dir: Path, change) -> Path:  # noqa: ANN001 - callable on the JSON document
    return edit_json(log_dir / "map", "log_map_archive_*.json", change)


def extract(root: Path):  # noqa: ANN201 - ExtractedScene
    (scene,) = av2.list_scenes(root, "val")
    return av2.extract_scene(root, scene, "val")


def first(section: dict) -> tuple[str, dict]:
    key = sorted(section)[0]
    return key, section[key]


def _set_nan_crossing(data: dict) -> None:
    first(data["pedestrian_crossings"])[1]["edge1"][1]["x"] = float("nan")


def _set_nan_area(data: dict) -> None:
    first(data["drivable_areas"])[1]["area_boundary"][3]["y"] = float("inf")


def _set_nan_lane(data: dict) -> None:
    first(data["lane_segments"])[1]["left_lane_boundary"][0]["z"] = float("nan")


def _two_point_area(data: dict) -> None:
    area = first(data["drivable_areas"])[1]
    area["area_boundary"] = area["area_boundary"][:2]


def _collinear_area(data: dict) -> None:
    area = first(data["drivable_areas"])[1]
    area["area_boundary"] = [{"x": float(i), "y": 2.0 * i, "z": 0.0} for i in range(5)]


def _bowtie_crossing(data: dict) -> None:
    crossing = first(data["pedestrian_crossings"])[1]
    crossing["edge2"] = crossing["edge2"][::-1]  # edge1 + reversed edge2 now crosses itself


BAD_MAPS = {
    # damage: (change, element, field, words)
    "nan_crossing_vertex": (_set_nan_crossing, "pedestrian_crossings", "edge1", "non-finite coordinate x = nan at vertex 1"),
    "inf_area_vertex": (_set_nan_area, "drivable_areas", "area_boundary", "non-finite coordinate y = inf at vertex 3"),
    "nan_lane_height": (_set_nan_lane, "lane_segments", "left_lane_boundary", "non-finite coordinate z = nan at vertex 0"),
    "two_point_area": (_two_point_area, "drivable_areas", "area_boundary", "degenerate polygon: 2 distinct vertices"),
    "collinear_area": (_collinear_area, "drivable_areas", "area_boundary", "vertices lie on one line"),
    "bowtie_crossing": (_bowtie_crossing, "pedestrian_crossings", "edge1 + edge2", "not a valid polygon (Self-intersection"),
}


@pytest.mark.parametrize("damage", list(BAD_MAPS))
def test_bad_av2_map_geometry_is_an_error_naming_file_element_and_field(av2_dataroot, tmp_path, damage):
    change, section, field_name, words = BAD_MAPS[damage]
    log_dir = copy_log(av2_dataroot, tmp_path)
    element_id = first(json.loads(next((log_dir / "map").glob("log_map_archive_*.json")).read_text())[section])[0]
    path = edit_map(log_dir, change)
    with pytest.raises(DatasetError) as caught:
        extract(tmp_path)
    error = caught.value
    assert (error.path, error.scene_id, error.field_name) == (str(path), LOG_ID, field_name)
    assert f"{section}[{element_id}]" in str(error) and words in str(error)


@pytest.fixture(scope="module")
def clean_av2(av2_dataroot):
    (scene,) = [s for s in av2.list_scenes(av2_dataroot, "val") if s.scene_id == LOG_ID]
    return av2.extract_scene(av2_dataroot, scene, "val")


def test_the_shared_log_needs_no_repair(clean_av2):
    assert clean_av2.map_repairs == {}


def test_self_intersecting_drivable_area_is_dropped_as_maptracker_and_counted(av2_dataroot, tmp_path, clean_av2):
    from shapely.geometry import Polygon

    def bowtie(data: dict) -> None:
        points = data["drivable_areas"][BOWTIE_AREA]["area_boundary"]
        points[1], points[2] = points[2], points[1]
        assert not Polygon([(p["x"], p["y"]) for p in points]).is_valid

    def delete(data: dict) -> None:
        del data["drivable_areas"][BOWTIE_AREA]

    edit_map(copy_log(av2_dataroot, tmp_path / "a"), bowtie)
    edit_map(copy_log(av2_dataroot, tmp_path / "b"), delete)
    repaired, deleted = extract(tmp_path / "a"), extract(tmp_path / "b")
    assert repaired.map_repairs == {AV2_DRIVABLE_AREA_DROPPED: 1} and deleted.map_repairs == {}
    assert repaired.gt_instances.equals(deleted.gt_instances)
    assert not repaired.gt_instances.equals(clean_av2.gt_instances)  # the area made boundaries: GT did change


def test_invalid_lane_polygon_is_counted(av2_dataroot, tmp_path):
    def flatten(data: dict) -> None:  # left boundary on the right one: the lane polygon has no area
        lane = first(data["lane_segments"])[1]
        lane["left_lane_boundary"] = list(lane["right_lane_boundary"])

    edit_map(copy_log(av2_dataroot, tmp_path), flatten)
    assert extract(tmp_path).map_repairs == {AV2_LANE_POLYGON_SKIPPED: 1}


# ---- nuScenes ------------------------------------------------------------------------------------
def _nusc_copy(root: Path, target: Path, change) -> Path:  # noqa: ANN001 - callable on the expansion JSON
    copy = Path(shutil.copytree(root, target))
    edit_json(copy / "maps" / "expansion", "*.json", change)
    return copy


def _nusc_extract(root: Path):  # noqa: ANN201 - ExtractedScene
    (info,) = nusc_extract.list_scenes(root, "val")
    return nusc_extract.extract_scene(root, info, "val")


def test_nan_nuscenes_node_is_an_error_naming_the_record_and_node(nusc_root, tmp_path):
    holder: dict = {}

    def poison(data: dict) -> None:
        segment = data["road_segment"][0]
        polygon = next(p for p in data["polygon"] if p["token"] == segment["polygon_token"])
        node_token = polygon["exterior_node_tokens"][2]
        next(n for n in data["node"] if n["token"] == node_token)["x"] = float("nan")
        holder.update(segment=segment["token"], node=node_token)

    root = _nusc_copy(nusc_root, tmp_path / "root", poison)
    with pytest.raises(DatasetError) as caught:
        _nusc_extract(root)
    error = caught.value
    assert error.path == str(next((root / "maps" / "expansion").glob("*.json")).resolve())
    assert error.scene_id == "scene-0103"
    assert error.field_name == f"polygon.exterior_node_tokens -> node {holder['node']} x, y"
    assert f"road_segment {holder['segment']}" in str(error) and "non-finite node coordinate" in str(error)


def test_invalid_nuscenes_polygon_is_dropped_as_the_devkit_and_counted(nusc_root, tmp_path):
    def bowtie(data: dict) -> None:
        segment = data["road_segment"][0]
        polygon = next(p for p in data["polygon"] if p["token"] == segment["polygon_token"])
        nodes = polygon["exterior_node_tokens"]
        nodes[1], nodes[2] = nodes[2], nodes[1]

    def delete(data: dict) -> None:
        data["road_segment"] = data["road_segment"][1:]

    repaired = _nusc_extract(_nusc_copy(nusc_root, tmp_path / "a", bowtie))
    deleted = _nusc_extract(_nusc_copy(nusc_root, tmp_path / "b", delete))
    assert repaired.map_repairs == {"nuscenes_road_segment_polygon_invalid_dropped": 1}
    assert deleted.map_repairs == {} and _nusc_extract(nusc_root).map_repairs == {}
    assert repaired.gt_instances.equals(deleted.gt_instances)
