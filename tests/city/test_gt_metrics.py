"""City GT (one instance per map element over every scene) and the city metrics (G-mAP, GAP)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from histrackmap.city.config import CityConfig
from histrackmap.city.fold import fold_scene
from histrackmap.city.gt import CityGT, GtElement, fold_gt
from histrackmap.city.metrics import city_metrics
from histrackmap.city.state import CityElement, CityError, CityMap, FoldedScene
from histrackmap.city.table import empty_city, read_gt, write_gt
from histrackmap.merge.geoparquet import frame_name_of
from histrackmap.metrics.config import MetricsConfig


def _build(scenes):
    city = empty_city("av2", "PIT", frame_name_of(scenes[0][2]))
    gt = CityGT("av2", "PIT")
    for frames, gt_instances, scene_map in scenes:
        scene_id = frames.column("scene_id")[0].as_py()
        city, _ = fold_scene(city, scene_id, scene_map, frames, CityConfig())
        gt = fold_gt(gt, scene_id, frames, gt_instances)
    return city, gt


def test_one_gt_instance_per_map_element(city_builders, tmp_path) -> None:
    street = city_builders["street_scene"]
    _, gt = _build([street("a", 0.0), street("b", 40.0, start_ns=10**12)])
    assert sorted(e.class_id for e in gt.elements) == [0, 1, 1, 2, 2]
    for element in gt.elements:
        assert element.scenes == ("a", "b")
        if element.class_id:  # each line is seen from x -30 to 146 by the two drives together
            assert element.geometry.geom_type == "LineString"
            assert element.geometry.length == pytest.approx(176.0, abs=1e-2)
        else:
            assert element.geometry.area == pytest.approx(52.0, abs=1e-2)
    write_gt(gt, "av2 city frame (PIT)", tmp_path / "city_gt.parquet")
    again = read_gt(tmp_path / "city_gt.parquet")
    assert [e.gt_id for e in again.elements] == [e.gt_id for e in gt.elements] and again.next_id == gt.next_id


def test_dividers_meeting_end_to_end_stay_two_instances(city_builders) -> None:
    x = np.linspace(-50, 200, 251)
    split = [(1, np.c_[x[x <= 50], np.full((x <= 50).sum(), 1.75)]), (1, np.c_[x[x >= 50], np.full((x >= 50).sum(), 1.75)])]
    _, gt = _build([city_builders["street_scene"]("a", 0.0, elements=split)])
    assert len(gt.elements) == 2


def test_gt_replayed_as_predictions_scores_one(city_builders) -> None:
    street = city_builders["street_scene"]
    city, gt = _build([street("a", 0.0), street("b", 40.0, start_ns=10**12)])
    scores = city_metrics(city, gt, MetricsConfig())
    assert scores["all"]["GmAP"] == pytest.approx(1.0) and scores["all"]["GMN_mGAP"] == pytest.approx(1.0)
    for short in ("ped", "div", "bou"):
        assert scores["all"][f"GmAP_{short}"] == pytest.approx(1.0)
        assert scores["all"][f"GMN_GAP_{short}"] == pytest.approx(1.0)
    assert scores["by_drives"]["2-3"]["GmAP"] == pytest.approx(1.0)  # -30..146: the median point is driven twice
    assert scores["by_drives"]["1"]["n_gt_div"] == 0 and scores["by_drives"]["1"]["GmAP"] is None


def _hand_city(pred_lines, gt_lines):
    area = shapely.box(-40, -20, 60, 20)
    elements = tuple(CityElement(k, 1, np.asarray(line, dtype=float), np.ones(len(line)), 0.9, 1, 0, ("a",))
                     for k, line in enumerate(pred_lines))
    city = CityMap("av2", "PIT", "av2 city frame (PIT)", elements, (FoldedScene("a", 0, 10, area, np.zeros((10, 2))),), len(elements))
    gt = CityGT("av2", "PIT", tuple(GtElement(k, 1, shapely.LineString(line), ("a",)) for k, line in enumerate(gt_lines)),
                len(gt_lines))
    return city, gt


def test_metrics_md_worked_examples_at_city_scale() -> None:
    a, b = [(0.0, 0.0), (10.0, 0.0)], [(10.0, 0.0), (20.0, 0.0)]
    scores = city_metrics(*_hand_city([[(0.0, 0.0), (20.0, 0.0)]], [a, b]), MetricsConfig())["all"]
    assert scores["GmAP_div"] == pytest.approx(1.0)  # one long prediction covers two GTs
    # GAP: its nearest GT at chamfer (2.5 + 0) / 2 = 1.25 m: a TP at 1.5 m only, recall 1/2 -> (0 + 0 + 0.5) / 3
    assert scores["GMN_GAP_div"] == pytest.approx(1 / 6)
    scores = city_metrics(*_hand_city([a], [a, b]), MetricsConfig())["all"]
    assert scores["GmAP_div"] == pytest.approx(0.5) and scores["GMN_GAP_div"] == pytest.approx(0.5)


def test_breakdown_by_drive_count(city_builders) -> None:
    street = city_builders["street_scene"]
    far = [(cls, line + [0.0, 500.0]) for cls, line in city_builders["street_elements"]()]
    once = street("a", 0.0)
    frames, gt_instances, scene_map = street("b", 0.0, elements=far, start_ns=10**12, y_m=500.0)
    frames2, gt2, map2 = street("c", 0.0, elements=far, start_ns=2 * 10**12, y_m=500.0)
    city, gt = _build([once, (frames, gt_instances, scene_map), (frames2, gt2, map2)])
    drop = [e for e in city.elements if e.class_id == 1 and e.xy[:, 1].mean() < 100][0]  # lose a once-driven divider
    city = CityMap(city.dataset, city.location, city.frame, tuple(e for e in city.elements if e is not drop),
                   city.scenes, city.next_id)
    scores = city_metrics(city, gt, MetricsConfig())
    assert scores["by_drives"]["1"]["n_gt_div"] == 2 and scores["by_drives"]["2-3"]["n_gt_div"] == 2
    assert scores["by_drives"]["1"]["GmAP_div"] == pytest.approx(0.5)
    assert scores["by_drives"]["2-3"]["GmAP_div"] == pytest.approx(1.0)
    assert scores["all"]["GmAP_div"] == pytest.approx(0.75)


def test_scene_off_the_map_is_refused(city_builders) -> None:
    frames, gt_instances, _ = city_builders["street_scene"]("a", 0.0)
    with pytest.raises(CityError, match="scene a: gt_instances: no ground-truth element"):
        fold_gt(CityGT("av2", "PIT"), "a", frames, gt_instances.slice(0, 0))
