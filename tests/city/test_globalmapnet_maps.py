"""GlobalMapNet saved global maps: read as GlobalMapNet writes them, scored by the city metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from histrackmap.city.config import CityConfig
from histrackmap.city.fold import fold_scene
from histrackmap.city.gt import CityGT, fold_gt
from histrackmap.city.metrics import city_metrics
from histrackmap.city.globalmapnet_maps import globalmapnet_city, read_globalmapnet_map
from histrackmap.city.state import CityError
from histrackmap.city.table import empty_city
from histrackmap.merge.geoparquet import frame_name_of
from histrackmap.metrics.config import MetricsConfig
from histrackmap.types import Roi

NAMES = {0: "ped", 1: "lane", 2: "road"}


def _saved_map(gt: CityGT, poses: np.ndarray, location: str = "PIT") -> dict:
    """The city GT written as GlobalMapNet's MapBuilder.save_map writes a map (crossings closed polylines)."""
    elements = []
    for element in gt.elements:
        for part in shapely.get_parts(element.geometry):
            coords = shapely.get_coordinates(part.exterior if element.class_id == 0 else part)
            elements.append({"category": NAMES[element.class_id], "coords": coords.tolist(),
                             "details": {"score": 0.8, "timestamp": 0}})
    pose_list = [[float(p[0, 3]), float(p[1, 3]), 0.0, float(np.cos(np.arctan2(p[1, 0], p[0, 0]) / 2)), 0.0, 0.0,
                  float(np.sin(np.arctan2(p[1, 0], p[0, 0]) / 2))] for p in poses]
    return {"meta_info": {"location": location, "scene_name": "a"}, "poses": pose_list, "map_elements": elements}


def test_a_saved_gt_map_scores_one_and_another_location_is_refused(city_builders, tmp_path) -> None:
    frames, gt_instances, scene_map = city_builders["street_scene"]("a", 0.0)
    gt = fold_gt(CityGT("av2", "PIT"), "a", frames, gt_instances)
    poses = city_builders["drive"](0.0, 20)
    path = tmp_path / "globalmapnet_a.json"
    path.write_text(json.dumps(_saved_map(gt, poses)))
    saved = read_globalmapnet_map(path, "av2", location="PIT")
    assert saved.table.num_rows == len(gt.elements) and saved.global_SE3_ego.shape == (20, 4, 4)
    np.testing.assert_allclose(saved.global_SE3_ego, poses, atol=1e-12)
    scores = city_metrics(globalmapnet_city(saved, "av2", Roi()), gt, MetricsConfig())["all"]
    assert scores["GmAP"] == pytest.approx(1.0) and scores["GMN_mGAP"] == pytest.approx(1.0)
    # the same file folds into our own city map like a scene map
    city, stats = fold_scene(empty_city("av2", "PIT", frame_name_of(saved.table)), "a", saved.table, frames, CityConfig())
    assert stats.n_new == len(gt.elements)
    with pytest.raises(CityError, match=r"globalmapnet_a.json: meta_info.location is 'PIT', not the city's 'MIA'"):
        read_globalmapnet_map(path, "av2", location="MIA")
    broken = _saved_map(gt, poses)
    broken["map_elements"][0]["category"] = "centerline"
    path.write_text(json.dumps(broken))
    with pytest.raises(CityError, match=r"map_elements\[0\].category 'centerline'"):
        read_globalmapnet_map(path, "av2")
