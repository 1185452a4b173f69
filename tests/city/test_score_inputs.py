"""The city score's kept per-element inputs: a score from kept (or written and read) inputs equals a
cold score bit for bit, and recomputes only what a fold step changed."""

from __future__ import annotations

import numpy as np

from histrackmap.city.config import CityConfig
from histrackmap.city.fold import fold_scene
from histrackmap.city.gt import CityGT, fold_gt
from histrackmap.city.metrics import city_metrics
from histrackmap.city.score_inputs import ScoreInputs
from histrackmap.city.score_table import read_score_inputs, write_score_inputs
from histrackmap.city.state import CityMap, FoldedScene
from histrackmap.city.table import empty_city
from histrackmap.merge.geoparquet import frame_name_of
from histrackmap.metrics.config import MetricsConfig


def _steps(city_builders):
    """(city, gt) after each of 3 scenes: two drives of one street, a third 500 m north."""
    street = city_builders["street_scene"]
    far = [(cls, line + [0.0, 500.0]) for cls, line in city_builders["street_elements"]()]
    scenes = [street("a", 0.0), street("b", 40.0, start_ns=10**12),
              street("c", 0.0, elements=far, start_ns=2 * 10**12, y_m=500.0)]
    city, gt, out = empty_city("av2", "PIT", frame_name_of(scenes[0][2])), CityGT("av2", "PIT"), []
    for frames, gt_instances, scene_map in scenes:
        scene_id = frames.column("scene_id")[0].as_py()
        city, _ = fold_scene(city, scene_id, scene_map, frames, CityConfig())
        gt = fold_gt(gt, scene_id, frames, gt_instances)
        out.append((city, gt))
    return out


def test_kept_inputs_score_as_a_cold_score_and_only_the_new_scene_s_elements_are_made(city_builders, tmp_path):
    steps = _steps(city_builders)
    config = MetricsConfig()
    inputs = ScoreInputs(config)
    for city, gt in steps:
        assert city_metrics(city, gt, config, inputs=inputs) == city_metrics(city, gt, config)  # == on floats: bit for bit
    city, gt = steps[-1]
    # the third scene (500 m away) made its own 5 GT and 5 fused elements; the street's were kept
    assert inputs.last == {"gt_new": 5, "pred_new": 5, "gt_cut": 5, "recounted": 0}
    write_score_inputs(inputs, tmp_path)
    again = read_score_inputs(tmp_path, config)
    assert city_metrics(city, gt, config, inputs=again) == city_metrics(city, gt, config)
    assert again.last == {"gt_new": 0, "pred_new": 0, "gt_cut": 0, "recounted": 0}  # nothing to do


def test_scenes_in_another_order_are_counted_again(city_builders):
    steps = _steps(city_builders)
    config = MetricsConfig()
    inputs = ScoreInputs(config)
    city, gt = steps[-1]
    city_metrics(city, gt, config, inputs=inputs)
    swapped = CityMap(city.dataset, city.location, city.frame, city.elements, city.scenes[::-1], city.next_id)
    assert city_metrics(swapped, gt, config, inputs=inputs) == city_metrics(swapped, gt, config)
    # counted again; the street's 5 GT elements are cut again (the union of b and a, in this order), the far 5 not
    assert inputs.last["recounted"] == 1 and inputs.last["gt_cut"] == 5 and inputs.last["gt_new"] == 0


def test_a_scene_added_adds_its_area_to_the_kept_elements_counts(city_builders):
    city, gt = _steps(city_builders)[0]
    inputs = ScoreInputs(MetricsConfig())
    gt_entries, pred_entries = inputs.update(city.scenes, gt.elements, city.elements)
    before = [e.counts.copy() for e in gt_entries + pred_entries]
    assert all(np.isin(c, (0, 1)).all() for c in before) and any(c.sum() for c in before)
    (scene,) = city.scenes
    again = city.scenes + (FoldedScene("a-again", 1, scene.n_frames, scene.area, scene.path),)  # the same drive twice
    gt_entries, pred_entries = inputs.update(again, gt.elements, city.elements)
    assert inputs.last == {"gt_new": 0, "pred_new": 0, "gt_cut": len(gt.elements), "recounted": 0}
    for counts, entry in zip(before, gt_entries + pred_entries):
        np.testing.assert_array_equal(entry.counts, 2 * counts)


def test_globalmapnet_gt_lines_kept_score_as_cold(city_builders, tmp_path):
    from histrackmap.city.gmn_gt import GmnMap

    steps = _steps(city_builders)
    street = city_builders["street_elements"]()
    far = [(cls, line + [0.0, 500.0]) for cls, line in street]
    gmn = GmnMap(np.array([c for c, _ in street + far], dtype=np.int64), tuple(line for _, line in street + far))
    config = MetricsConfig()
    inputs = ScoreInputs(config)
    for city, gt in steps:
        assert city_metrics(city, gt, config, gmn, inputs=inputs) == city_metrics(city, gt, config, gmn)
    assert inputs.last["gt_cut"] == 5 + 5  # the third scene: its 5 GT elements and the 5 far GMN lines it meets
    write_score_inputs(inputs, tmp_path)
    city, gt = steps[-1]
    again = read_score_inputs(tmp_path, config)
    assert city_metrics(city, gt, config, gmn, inputs=again) == city_metrics(city, gt, config, gmn)
    assert again.last["gt_cut"] == 0
