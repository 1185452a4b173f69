"""Duplicate suppression of decoded queries (issue 25), on polylines whose distances are worked out by hand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import DecoderOutput
from histrackmap.model.geometry import normalize_points
from histrackmap.model.model import FrameOutput, HisTrackMap, TrackState
from histrackmap.model.suppression import (SUPPRESSED_SCORE_FACTOR, chamfer_matrix, close_pairs, duplicates,
                                           inherited_tracks, priority_order, rescored)


def _line(y: float, x0: float = -10.0, x1: float = 10.0, count: int = 5) -> torch.Tensor:
    """A horizontal polyline at `y` metres, `count` points from x0 to x1."""
    return torch.stack([torch.linspace(x0, x1, count), torch.full((count,), y)], dim=-1)


def test_chamfer_is_the_mean_of_the_two_directed_means() -> None:
    """A = (0,0) (1,0) (2,0), B = (0,0) (6,0): A -> B nearest 0, 1, 2 (mean 1); B -> A 0, 4 (mean 2);
    chamfer (1 + 2) / 2 = 1.5. Parallel lines 0.5 m apart (same x): every nearest point 0.5 m -> 0.5."""
    a = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    b = torch.tensor([[[0.0, 0.0], [6.0, 0.0]]])
    assert chamfer_matrix(a, b).item() == pytest.approx(1.5)
    assert chamfer_matrix(b, a).item() == pytest.approx(1.5)
    lines = torch.stack([_line(0.0), _line(0.5)])
    assert chamfer_matrix(lines, lines).numpy() == pytest.approx(np.array([[0.0, 0.5], [0.5, 0.0]]), abs=1e-6)
    assert chamfer_matrix(lines[:0], lines).shape == (0, 2)


def test_a_query_near_a_kept_query_of_its_class_is_suppressed_in_priority_order() -> None:
    """q0 at y 0, q1 at y 0.5, q2 at y 3 (class 1), q3 at y 0 of class 2; order q1, q0, q2, q3; 1 m:
    q1 kept; q0 0.5 m from q1 -> suppressed; q2 3 m away -> kept; q3 is another class -> kept."""
    points = torch.stack([_line(0.0), _line(0.5), _line(3.0), _line(0.0)])
    suppressed = duplicates(points, np.array([1, 1, 1, 2]), np.array([1, 0, 2, 3]), 1.0)
    assert suppressed.tolist() == [True, False, False, False]


def test_only_kept_queries_suppress_and_queries_outside_the_order_are_left_alone() -> None:
    """A chain y 0, 0.8, 1.6 at 1 m: q1 (0.8 from q0) suppressed; q2 is 0.8 from q1 but q1 was
    suppressed, and 1.6 from q0 -> kept. q3 (y 0.1) is not in the order: untouched, suppresses nothing."""
    points = torch.stack([_line(0.0), _line(0.8), _line(1.6), _line(0.1)])
    suppressed = duplicates(points, np.zeros(4, dtype=np.int64), np.array([0, 1, 2]), 1.0)
    assert suppressed.tolist() == [False, True, False, False]
    assert not duplicates(points, np.zeros(4, dtype=np.int64), np.array([0, 1, 2]), 0.0).any()  # off


def test_priority_is_continued_tracks_then_newborns_then_the_rest_each_by_score() -> None:
    """Detections S 0.9 (kept), 0.3, 0.6 (kept); tracks S 0.55, 0.7 (both kept):
    tracks 4 (0.7), 3 (0.55); newborns 0 (0.9), 2 (0.6); then 1."""
    order = priority_order(np.array([0.9, 0.3, 0.6, 0.55, 0.7]), 3, np.array([True, False, True]),
                           np.array([True, True]))
    assert order.tolist() == [4, 3, 0, 2, 1]


def test_rescored_scales_the_suppressed_scores_only() -> None:
    out = rescored(np.array([0.8, 0.6]), np.array([False, True]))
    assert out.tolist() == pytest.approx([0.8, 0.6 * SUPPRESSED_SCORE_FACTOR])


def _frame(config: ModelConfig, metres: list[torch.Tensor], classes: list[int], scores: list[float],
           num_detection: int) -> FrameOutput:
    """A decoded frame of one layer: logit of `classes[k]` = logit(scores[k]), the others -10."""
    points = normalize_points(torch.stack([torch.nn.functional.interpolate(
        m.T[None], size=config.num_points, mode="linear", align_corners=True)[0].T for m in metres]), config.roi)
    logits = torch.full((len(scores), 3), -10.0)
    logits[torch.arange(len(scores)), torch.tensor(classes)] = torch.logit(torch.tensor(scores))
    decoded = DecoderOutput(points=points[None], logits=logits[None], queries=torch.zeros(len(scores), 4))
    state = TrackState.empty(config)
    empty = np.zeros((0, *config.bev_shape), dtype=np.float32)
    return FrameOutput(decoder=decoded, num_detection=num_detection, bev=torch.zeros(1), seg_logits=None,
                       warped_history=empty, valid=empty.astype(bool), state=state)


def test_select_does_not_give_birth_to_a_detection_that_re_detects_a_track() -> None:
    """2 detections + 1 track (tau_det 0.4, tau_track 0.5, 1 m): the track (S 0.6, y 2) continues; the
    detection 0 (S 0.9, y 2.3: 0.3 m from the track) would be born -> suppressed; detection 1 (S 0.8,
    y -5) is born. With duplicate_m 0 both detections are born."""
    config = ModelConfig.tiny()
    model = HisTrackMap(config)
    output = _frame(config, [_line(2.3), _line(-5.0), _line(2.0)], [1, 1, 1], [0.9, 0.8, 0.6], 2)
    selection = model.select(output)
    assert selection.keep_detection.tolist() == [False, True]
    assert selection.keep_track.tolist() == [True]
    assert selection.suppressed.tolist() == [True, False, False]
    scores = dataclasses.replace(output, suppressed=selection.suppressed).output_scores
    assert scores.tolist() == pytest.approx([0.9 * SUPPRESSED_SCORE_FACTOR, 0.8, 0.6], abs=1e-6)
    model.config = dataclasses.replace(config, duplicate_m=0.0)
    assert model.select(output).keep_detection.tolist() == [True, True]


def test_select_ends_the_weaker_of_two_converging_tracks() -> None:
    """No detection kept (S 0.1); tracks S 0.7 at y 0 and S 0.9 at y 0.4 (0.4 m apart): the 0.9 one
    continues, the 0.7 one ends."""
    config = ModelConfig.tiny()
    output = _frame(config, [_line(8.0), _line(0.0), _line(0.4)], [0, 0, 0], [0.1, 0.7, 0.9], 1)
    selection = HisTrackMap(config).select(output)
    assert selection.keep_track.tolist() == [False, True]
    assert selection.keep_detection.tolist() == [False]


def test_a_newborn_near_an_ended_track_continues_it_nearest_first_once_each() -> None:
    """Newborns 0 (S 0.9, y 0.2) and 1 (S 0.8, y 0.1); ended tracks 2 (y 0) and 3 (y 5), one class, 1 m:
    newborn 0 chooses first and takes track 2 (0.2 m); newborn 1 (0.1 m from track 2, taken) is 4.9 m
    from track 3 -> a new track. Another class never continues."""
    points = torch.stack([_line(0.2), _line(0.1), _line(0.0), _line(5.0)])
    scores = np.array([0.9, 0.8, 0.3, 0.2])
    out = inherited_tracks(points, np.zeros(4, dtype=np.int64), scores, np.array([0, 1]), np.array([2, 3]), 1.0)
    assert out.tolist() == [2, -1]
    other = inherited_tracks(points, np.array([1, 1, 2, 2]), scores, np.array([0, 1]), np.array([2, 3]), 1.0)
    assert other.tolist() == [-1, -1]


def test_next_state_gives_the_re_detection_the_ended_tracks_id() -> None:
    """A track (id 42, S 0.3 < tau_track: it ends) at y 0 and a detection (S 0.9) at y 0.4: the newborn
    carries id 42 on and no fresh id is used (next_id stays 43). A detection far away gets id 43."""
    config = ModelConfig.tiny()
    model = HisTrackMap(config)
    output = _frame(config, [_line(0.4), _line(-8.0), _line(0.0)], [1, 1, 1], [0.9, 0.7, 0.3], 2)
    state = dataclasses.replace(
        output.state, track_ids=np.array([42]), class_ids=torch.tensor([1]), queries=torch.zeros(1, 4),
        points=output.decoder.points[-1][2:], history=np.zeros((1, *config.bev_shape), dtype=np.float32), next_id=43)
    output = dataclasses.replace(output, state=state, warped_history=state.history,
                                 valid=state.history > config.tau_map)
    selection = model.select(output)
    assert selection.keep_track.tolist() == [False]
    assert selection.inherit.tolist() == [0, -1]
    new_state, chosen = model.next_state(output, selection)
    assert chosen.tolist() == [0, 1]
    assert new_state.track_ids.tolist() == [42, 43]
    assert new_state.next_id == 44


def test_inheritance_looks_at_where_the_ending_track_was_not_at_its_decoded_points() -> None:
    """The ending track (id 42, class 1) decodes at y -12 (trained towards "no object", its points need not
    be near its element) but its references (last frame's points, moved) are at y 0; a newborn at y 2
    (2 m from the references, 14 m from the decoded points) continues it with inherit_m 3 and not with 1.5."""
    config = dataclasses.replace(ModelConfig.tiny(), inherit_m=3.0)
    output = _frame(config, [_line(2.0), _line(-12.0)], [1, 1], [0.9, 0.3], 1)
    references = normalize_points(torch.nn.functional.interpolate(
        _line(0.0).T[None], size=config.num_points, mode="linear", align_corners=True)[0].T[None], config.roi)
    state = dataclasses.replace(output.state, track_ids=np.array([42]), class_ids=torch.tensor([1]))
    output = dataclasses.replace(output, state=state, references=references)
    assert HisTrackMap(config).select(output).inherit.tolist() == [0]
    assert HisTrackMap(dataclasses.replace(config, inherit_m=1.5)).select(output).inherit.tolist() == [-1]


def _all_pairs_duplicates(points: torch.Tensor, classes: np.ndarray, order: np.ndarray, threshold_m: float) -> np.ndarray:
    """The greedy walk over the full chamfer matrix: the definition the pruned search must equal."""
    walked_classes = classes[order]
    close = (chamfer_matrix(points[order], points[order]).numpy() < threshold_m) \
        & (walked_classes[:, None] == walked_classes[None, :])
    kept, suppressed = np.zeros(len(order), dtype=bool), np.zeros(len(points), dtype=bool)
    for rank in range(len(order)):
        if close[rank, :rank][kept[:rank]].any():
            suppressed[order[rank]] = True
        else:
            kept[rank] = True
    return suppressed


def test_pruned_pairs_give_the_all_pairs_walk_on_random_frames() -> None:
    """close_pairs computes only same-class pairs whose box bound is under the threshold: the walk
    must not change (300 random frames of 2-130 polylines, spreads 0.1-5 m, thresholds 0.5-6 m)."""
    rng = np.random.default_rng(0)
    for _ in range(300):
        count = int(rng.integers(2, 130))
        centres = torch.tensor(rng.uniform(-30.0, 30.0, (count, 1, 2)))
        points = (centres + torch.tensor(rng.normal(0.0, rng.uniform(0.1, 5.0), (count, 20, 2)))).float()
        classes = rng.integers(0, 3, count)
        order = rng.permutation(count)[:int(rng.integers(2, count + 1))]
        threshold = float(rng.uniform(0.5, 6.0))
        np.testing.assert_array_equal(duplicates(points, classes, order, threshold),
                                      _all_pairs_duplicates(points, classes, order, threshold))


def test_close_pairs_are_the_chamfer_distances_under_the_threshold_and_inf_elsewhere() -> None:
    line = torch.stack([torch.linspace(0.0, 10.0, 11), torch.zeros(11)], dim=-1)
    points = torch.stack([line, line + torch.tensor([0.0, 0.4]), line + torch.tensor([0.0, 3.0]), line])
    classes = np.array([1, 1, 1, 2])
    distance = close_pairs(points, points, classes, classes, 1.0)
    assert distance[0, 1] == pytest.approx(0.4, abs=1e-6) and distance[1, 0] == pytest.approx(0.4, abs=1e-6)
    assert np.isinf(distance[0, 2]) and np.isinf(distance[0, 3])  # 3 m apart; another class
    assert distance[0, 0] == 0.0
