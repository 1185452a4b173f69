"""fold_scene: GlobalMapNet-style fusion of scene maps into one city map, with evidence."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import shapely

from histrackmap.city.config import CityConfig
from histrackmap.city.distance import hungarian_pairs, two_way_cost
from histrackmap.city.fold import fold_scene
from histrackmap.city.splice import average_splice, fused_score, mean_splice, replace_splice
from histrackmap.city.state import CityError
from histrackmap.city.table import city_paths, empty_city, read_city, write_city
from histrackmap.merge.geoparquet import frame_name_of, with_geo_metadata

LINE = np.array([[0.0, 0.0], [10.0, 0.0]])


def test_two_way_cost_by_hand() -> None:
    parallel = np.array([[0.0, 1.0], [10.0, 1.0]])
    short_on_long = np.array([[2.0, 0.0], [4.0, 0.0]])
    cost = two_way_cost([LINE], [parallel, short_on_long], 100, 5.0)
    assert cost[0, 0] == pytest.approx(1.0)
    assert cost[0, 1] == pytest.approx(0.0)  # min of the two directions: the short one lies on the long one
    # a line 3 m away is beyond a 2 m cutoff: not evaluated
    assert np.isinf(two_way_cost([LINE], [LINE + [0.0, 3.0]], 100, 2.0)[0, 0])
    assert hungarian_pairs(np.array([[0.2, 0.1], [0.1, 5.0]]), 1.0) == [(0, 1), (1, 0)]
    assert hungarian_pairs(np.array([[3.0]]), 1.0) == []


def test_replace_splice_by_projection() -> None:
    # the scene's line projects onto [4, 10] of the city line: city vertices there are replaced
    out = replace_splice(np.array([[0.0, 0.0], [4.0, 0.0], [8.0, 0.0], [10.0, 0.0]]),
                         np.array([[20.0, 0.5], [4.0, 0.5]]), 0.0)  # runs the other way: turned first
    np.testing.assert_allclose(out, [[0.0, 0.0], [4.0, 0.5], [20.0, 0.5]])


def test_average_splice_is_a_running_mean() -> None:
    xy, weights = average_splice(LINE, np.array([1.0, 1.0]), LINE + [0.0, 1.0], 0.0)
    np.testing.assert_allclose(xy[:, 1], 0.5)
    np.testing.assert_allclose(weights, 2.0)
    xy, _ = average_splice(LINE, np.array([3.0, 3.0]), LINE + [0.0, 1.0], 0.0)  # three drives at y 0, one at 1
    np.testing.assert_allclose(xy[:, 1], 0.25)


def test_mean_splice_averages_the_drives_where_the_lines_run_together_and_extends_by_projection() -> None:
    city = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    # a scene line 1 m to the left over x 5 .. 25: inside the city line's span its vertices move to the
    # mean of 1 drive at y 0 (weight 1) and this one (y 0.5, weight 2); the vertex past the end stays
    xy, weights = mean_splice(city, np.ones(3), np.array([[5.0, 1.0], [15.0, 1.0], [25.0, 1.0]]), 0.0, 2.0)
    np.testing.assert_allclose(xy, [[0.0, 0.0], [5.0, 0.5], [15.0, 0.5], [25.0, 1.0]])
    np.testing.assert_allclose(weights, [1.0, 2.0, 2.0, 1.0])
    # three drives averaged at y 0 already: a fourth at y 1 moves them a quarter
    xy, weights = mean_splice(city, np.full(3, 3.0), np.array([[5.0, 1.0], [15.0, 1.0]]), 0.0, 2.0)
    np.testing.assert_allclose(xy[1:3, 1], 0.25)
    np.testing.assert_allclose(weights[1:3], 4.0)
    # beyond the reach the scene's vertex is taken as it is (replace)
    xy, _ = mean_splice(city, np.ones(3), np.array([[5.0, 3.0], [15.0, 3.0]]), 0.0, 2.0)
    np.testing.assert_allclose(xy[1:3, 1], 3.0)


def test_evidence_score_is_a_noisy_or_of_the_drives() -> None:
    assert fused_score(0.5, 0.5, LINE, LINE, "evidence") == pytest.approx(0.75)
    assert fused_score(0.75, 0.2, LINE, LINE, "evidence") == pytest.approx(0.8)


def test_length_weighted_score() -> None:
    # 10 m city line at 0.9, a 4 m scene part at 0.5 inside it: (0.9 x 6 + 0.5 x 4) / 10
    assert fused_score(0.9, 0.5, LINE, np.array([[2.0, 0.0], [6.0, 0.0]])) == pytest.approx(0.74)


def _fold(scenes, config=CityConfig()):
    frames, _, first_map = scenes[0]
    city = empty_city("av2", "PIT", frame_name_of(first_map))
    stats = []
    for frames, _, scene_map in scenes:
        city, step = fold_scene(city, frames.column("scene_id")[0].as_py(), scene_map, frames, config)
        stats.append(step)
    return city, stats


@pytest.mark.parametrize("splice", ["average", "mean", "replace"])
def test_one_street_driven_twice_is_one_element_per_gt_element(city_builders, splice: str) -> None:
    street = city_builders["street_scene"]
    a = street("a", 0.0)  # drives x 0 .. 76 (sees -30 .. 106)
    b = street("b", 40.0, start_ns=10**12)  # drives x 40 .. 116 (sees 10 .. 146)
    city, stats = _fold([a, b], CityConfig(splice=splice))
    assert (stats[0].n_new, stats[1].n_new, stats[1].n_matched) == (5, 0, 5)
    assert len(city.elements) == 5  # 2 dividers, 2 kerbs, 1 crossing: one each
    for element in city.elements:
        assert element.scenes == ("a", "b") and element.n_observed == 2 and element.n_unseen == 0
        if not element.is_crossing:  # spans both drives: -30 .. 146
            x = element.xy[:, 0]
            assert x.min() == pytest.approx(-30.0, abs=1e-6) and x.max() == pytest.approx(146.0, abs=1e-6)
            assert np.abs(np.abs(element.xy[:, 1]) - (1.75 if element.class_id == 1 else 7.0)).max() < 1e-6
        else:
            assert shapely.Polygon(element.xy).area == pytest.approx(4.0 * 13.0, rel=1e-9)
    assert [s.scene_id for s in city.scenes] == ["a", "b"]


def test_element_driven_past_unseen_drops_out(city_builders) -> None:
    street = city_builders["street_scene"]
    elements = city_builders["street_elements"]()
    without_crossing = elements[:4]
    first = street("a", 0.0)
    later = [street(name, 0.0, start_ns=(k + 1) * 10**12, elements=without_crossing)
             for k, name in enumerate(("b", "c", "d"))]
    city, stats = _fold([first, *later[:2]])
    crossing = [e for e in city.elements if e.is_crossing]
    assert len(crossing) == 1 and crossing[0].n_unseen == 2 and crossing[0].n_observed == 1
    city, stats = _fold([first, *later])
    assert not any(e.is_crossing for e in city.elements)  # 3 drives past unseen > 1 observation
    assert stats[-1].n_dropped == 1 and city.n_dropped == 1
    # a drive elsewhere (x 400 ..) does not count against it
    far = street("e", 400.0, start_ns=9 * 10**12, elements=city_builders["street_elements"](300.0, 600.0))
    city, _ = _fold([first, *later[:2], far])
    assert [e.n_unseen for e in city.elements if e.is_crossing] == [2]


def test_duplicates_are_removed_keeping_the_higher_score(city_builders) -> None:
    frames, _, scene_map = city_builders["street_scene"]("a", 0.0)
    geoms = shapely.from_wkb(scene_map.column("geometry").to_numpy(zero_copy_only=False))
    divider = int(np.flatnonzero(scene_map.column("class_id").to_numpy() == 1)[0])
    twin = shapely.affinity.translate(geoms[divider], 0.0, 0.3)
    extra = scene_map.slice(divider, 1)
    extra = extra.set_column(extra.schema.get_field_index("geometry"), "geometry", pa.array([shapely.to_wkb(twin)]))
    extra = extra.set_column(extra.schema.get_field_index("score"), "score", pa.array([0.95], pa.float32()))
    doubled = with_geo_metadata(pa.concat_tables([scene_map, extra]), frame_name_of(scene_map))
    alone, _ = _fold([(frames, None, doubled)], CityConfig(dedup="iou"))
    assert len(alone.elements) == 6  # two elements of one scene map are never each other's duplicates
    frames_b = city_builders["frames"](city_builders["drive"](0.0, 20), "b", start_ns=10**12)
    doubled = doubled.set_column(doubled.schema.get_field_index("scene_id"), "scene_id", pa.array(["b"] * doubled.num_rows))
    # a later scene's map holds the twin: matched elements are spliced, the twin is new and duplicates a kept one
    city, stats = _fold([(frames, None, scene_map), (frames_b, None, doubled)], CityConfig(dedup="iou"))
    assert stats[1].n_deduped == 1 and len(city.elements) == 5
    kept = [e for e in city.elements if e.class_id == 1 and e.xy[:, 1].mean() > 0]
    assert kept[0].score == pytest.approx(0.95) and kept[0].xy[:, 1].mean() == pytest.approx(2.05)


def test_fold_resumes_from_its_tables(tmp_path, city_builders) -> None:
    street = city_builders["street_scene"]
    a, b = street("a", 0.0), street("b", 40.0, start_ns=10**12)
    whole, _ = _fold([a, b])
    half, _ = _fold([a])
    write_city(half, *city_paths(tmp_path))
    resumed = read_city(*city_paths(tmp_path))
    resumed, _ = fold_scene(resumed, "b", b[2], b[0], CityConfig())
    assert [e.element_id for e in resumed.elements] == [e.element_id for e in whole.elements]
    for x, y in zip(resumed.elements, whole.elements):
        np.testing.assert_allclose(x.xy, y.xy)
        assert (x.scenes, x.n_observed, x.score) == (y.scenes, y.n_observed, pytest.approx(y.score, rel=1e-6))
    assert resumed.next_id == whole.next_id


def test_bad_scenes_are_refused_naming_the_scene(city_builders) -> None:
    street = city_builders["street_scene"]
    frames, _, scene_map = street("a", 0.0)
    city = empty_city("av2", "PIT", frame_name_of(scene_map))
    with pytest.raises(CityError, match="scene a: global_map is empty"):
        fold_scene(city, "a", scene_map.slice(0, 0), frames, CityConfig())
    other = with_geo_metadata(scene_map, "av2 city frame (MIA)")
    with pytest.raises(CityError, match=r"scene a: global_map geo.frame 'av2 city frame \(MIA\)'"):
        fold_scene(city, "a", other, frames, CityConfig())
    wrong_city = empty_city("av2", "MIA", frame_name_of(scene_map))
    with pytest.raises(CityError, match="scene a: frames.location"):
        fold_scene(wrong_city, "a", scene_map, frames, CityConfig())
    city, _ = fold_scene(city, "a", scene_map, frames, CityConfig())
    with pytest.raises(CityError, match="scene a: already folded"):
        fold_scene(city, "a", scene_map, frames, CityConfig())


def test_absorb_splices_a_second_piece_along_a_city_element_instead_of_a_duplicate(city_builders) -> None:
    first = city_builders["street_scene"]("a", 0.0)
    frames, _, scene_map = city_builders["street_scene"]("b", 0.0, start_ns=10**12)
    geoms = shapely.from_wkb(scene_map.column("geometry").to_numpy(zero_copy_only=False))
    divider = int(np.flatnonzero(scene_map.column("class_id").to_numpy() == 1)[0])
    # the scene's map also holds a 20 m piece 0.8 m off that divider (a track that broke off): too far
    # for the dedup (0.5 m buffers), within the divider's 1 m match distance
    piece = shapely.affinity.translate(shapely.clip_by_rect(geoms[divider], 10.0, -50.0, 30.0, 50.0), 0.0, 0.8)
    extra = scene_map.slice(divider, 1)
    extra = extra.set_column(extra.schema.get_field_index("geometry"), "geometry", pa.array([shapely.to_wkb(piece)]))
    doubled = with_geo_metadata(pa.concat_tables([scene_map, extra]), frame_name_of(scene_map))
    city, stats = _fold([first, (frames, None, doubled)])
    assert stats[1].n_new == 1 and len(city.elements) == 6  # GlobalMapNet's builder: a new element
    city, stats = _fold([first, (frames, None, doubled)], CityConfig(absorb=True))
    assert stats[1].n_new == 0 and len(city.elements) == 5
    refined = [e for e in city.elements if e.class_id == 1 and np.abs(e.xy[:, 1] - 2.55).min() < 1e-6]
    assert len(refined) == 1 and refined[0].n_observed == 2 and refined[0].scenes == ("a", "b")
