"""Hungarian matching with permutation-equivalent GT orders (hand examples)."""

from __future__ import annotations

import numpy as np
import torch

from histrackmap.training.matcher import (
    MatchCosts, equivalent_orders, focal_class_cost, hungarian_match, is_closed, order_tables, point_distances,
)


def _line(n: int = 5) -> torch.Tensor:
    t = torch.linspace(0.1, 0.9, n)
    return torch.stack([t, 0.3 + 0.2 * t], dim=-1)


def test_order_tables_by_hand() -> None:
    open_orders, closed_orders = order_tables(5)
    assert open_orders.tolist() == [[0, 1, 2, 3, 4], [4, 3, 2, 1, 0]]
    # 4 distinct points: shifts 0..3 forward, then the 4 shifts of the reversed ring; each re-closed
    assert closed_orders.tolist() == [
        [0, 1, 2, 3, 0], [1, 2, 3, 0, 1], [2, 3, 0, 1, 2], [3, 0, 1, 2, 3],
        [3, 2, 1, 0, 3], [2, 1, 0, 3, 2], [1, 0, 3, 2, 1], [0, 3, 2, 1, 0],
    ]


def test_a_reversed_polyline_matches_the_reversed_order() -> None:
    gt = _line()[None]
    orders, valid = equivalent_orders(gt, torch.tensor([False]))
    assert valid.tolist() == [[True, True] + [False] * 6]
    prediction = gt.flip(1) + 0.01  # the same line drawn from the other end, slightly off
    distance, order = point_distances(prediction, orders, valid)
    assert order.tolist() == [[1]]
    assert torch.allclose(distance, torch.tensor([[0.02]]), atol=1e-6)  # |du| + |dv| = 0.02 per point


def test_a_closed_shape_matches_the_right_cyclic_shift() -> None:
    square = torch.tensor([[0.2, 0.2], [0.6, 0.2], [0.6, 0.6], [0.2, 0.6], [0.2, 0.2]])[None]
    assert is_closed(square).tolist() == [True]
    orders, valid = equivalent_orders(square, torch.tensor([True]))
    assert valid.all()
    # starts at the third corner and runs clockwise (reversed): corners 2, 1, 0, 3, 2
    prediction = torch.tensor([[[0.6, 0.6], [0.6, 0.2], [0.2, 0.2], [0.2, 0.6], [0.6, 0.6]]])
    distance, order = point_distances(prediction, orders, valid)
    assert distance.tolist() == [[0.0]]
    assert order.item() == 5  # order_tables(5)[1][5] == [2, 1, 0, 3, 2]
    assert torch.equal(orders[0, order.item()], prediction[0])


def test_hungarian_assigns_the_cheaper_pairs() -> None:
    # two GT lines, three queries: query 2 sits on GT 0 reversed, query 0 on GT 1; query 1 is far
    gt = torch.stack([_line(), _line() + torch.tensor([0.0, 0.4])])
    orders, valid = equivalent_orders(gt, torch.tensor([False, False]))
    points = torch.stack([gt[1] + 0.005, torch.full((5, 2), 0.95), gt[0].flip(0)])
    logits = torch.tensor([[-2.0, 2.0, -2.0], [-2.0, 2.0, -2.0], [2.0, -2.0, -2.0]])
    match = hungarian_match(logits, points, torch.tensor([0, 1]), orders, valid, MatchCosts())
    pairs = sorted(zip(match.query_index.tolist(), match.gt_index.tolist(), match.order_index.tolist()))
    assert pairs == [(0, 1, 0), (2, 0, 1)]


def test_focal_class_cost_by_hand() -> None:
    p = 0.8
    logit = float(np.log(p / (1 - p)))
    cost = focal_class_cost(torch.tensor([[logit, 0.0, 0.0]]), torch.tensor([0]), 0.25, 2.0)
    expected = 0.25 * (1 - p) ** 2 * -np.log(p) - 0.75 * p ** 2 * -np.log(1 - p)
    assert abs(cost.item() - expected) < 1e-6


def test_empty_inputs_give_no_match() -> None:
    orders, valid = equivalent_orders(torch.zeros(0, 5, 2), torch.zeros(0, dtype=torch.bool))
    match = hungarian_match(torch.zeros(3, 3), torch.rand(3, 5, 2), torch.zeros(0, dtype=torch.long), orders, valid,
                            MatchCosts())
    assert len(match) == 0


def test_one_to_many_gives_each_instance_up_to_k_queries() -> None:
    from histrackmap.training.matcher import one_to_many_match

    # GT 0 a line, GT 1 the same line 0.4 higher; queries 0, 2 near GT 0 (0 exact), 1 on GT 1, 3 far
    gt = torch.stack([_line(), _line() + torch.tensor([0.0, 0.4])])
    orders, valid = equivalent_orders(gt, torch.tensor([False, False]))
    points = torch.stack([gt[0], gt[1], gt[0] + 0.01, torch.full((5, 2), 0.95)])
    logits = torch.zeros(4, 3)
    classes = torch.tensor([1, 1])
    pairs = lambda m: sorted(zip(m.query_index.tolist(), m.gt_index.tolist()))  # noqa: E731
    # K = 1 is the one-to-one matching: queries 0 and 1
    assert pairs(one_to_many_match(logits, points, classes, orders, valid, MatchCosts(), 1)) == [(0, 0), (1, 1)]
    # K = 2: GT 0 also takes query 2 (cost 50 x 0.02), GT 1 the far query 3 (every copy gets a query)
    match = one_to_many_match(logits, points, classes, orders, valid, MatchCosts(), 2)
    assert pairs(match) == [(0, 0), (1, 1), (2, 0), (3, 1)]
    # K = 3 with 4 queries: 6 copies, 4 queries: still each query once
    assert len(one_to_many_match(logits, points, classes, orders, valid, MatchCosts(), 3)) == 4
