"""Hungarian matching of detection queries to GT instances, with permutation-equivalent targets.

A GT polyline of N_p points has several equally valid point orders (MapTR / MapTracker):

- open polyline: both directions (2 orders);
- closed polyline (first point == last point, e.g. a ped crossing): every cyclic shift of its
  N_p - 1 distinct points, in both directions, re-closed (2 (N_p - 1) orders).

The point distance between a prediction and a GT instance is the minimum over the instance's orders
of the mean per-point L1 distance `|du| + |dv|` (ROI-normalised coordinates); the order reaching the
minimum is the regression target. The matching cost (DETR / Deformable DETR) is

    cost = class_cost * focal_cost(logits, gt class) + points_cost * point distance

with MapTracker's weights 5.0 and 50.0, solved by `scipy.optimize.linear_sum_assignment`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from torch import Tensor

CLOSED_TOLERANCE = 1e-6
"""A GT polyline is closed when its first and last points are this close (ROI-normalised)."""


@dataclass(frozen=True)
class MatchCosts:
    class_cost: float = 5.0
    points_cost: float = 50.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0


@dataclass(frozen=True)
class Match:
    """Matched pairs: query `query_index[k]` <-> GT `gt_index[k]` with GT order `order_index[k]`."""

    query_index: NDArray[np.int64]
    gt_index: NDArray[np.int64]
    order_index: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.query_index)

    @classmethod
    def empty(cls) -> "Match":
        none = np.zeros(0, dtype=np.int64)
        return cls(none, none, none)


def order_tables(num_points: int) -> tuple[Tensor, Tensor]:
    """Index tables `(open (2, N_p), closed (2 (N_p - 1), N_p))` listing each equivalent point order."""
    forward = torch.arange(num_points)
    open_orders = torch.stack([forward, forward.flip(0)])
    distinct = num_points - 1
    shifts = torch.arange(distinct)[:, None]
    positions = torch.arange(distinct)[None, :]
    rolled = (positions + shifts) % distinct  # shift s: starts at point s
    reversed_rolled = (distinct - 1 - rolled) % distinct  # the reversed ring, shifted
    orders = torch.cat([rolled, reversed_rolled], dim=0)
    closed_orders = torch.cat([orders, orders[:, :1]], dim=1)  # re-close: repeat the first point
    return open_orders, closed_orders


def is_closed(points: Tensor) -> Tensor:
    """(G,) whether each (G, N_p, 2) polyline ends where it starts."""
    return (points[:, 0] - points[:, -1]).abs().amax(dim=-1) <= CLOSED_TOLERANCE


def equivalent_orders(points: Tensor, closed: Tensor) -> tuple[Tensor, Tensor]:
    """Every equivalent order of each GT polyline.

    `points` (G, N_p, 2), `closed` (G,) -> `(orders (G, O, N_p, 2), valid (G, O))` with
    O = 2 (N_p - 1); an open polyline's 2 orders are followed by padding (valid False).
    """
    count, num_points = points.shape[:2]
    open_orders, closed_orders = order_tables(num_points)
    total = closed_orders.shape[0]
    padded_open = torch.cat([open_orders, open_orders[:1].expand(total - 2, -1)], dim=0)
    table = torch.where(closed[:, None, None].to(points.device), closed_orders.to(points.device)[None],
                        padded_open.to(points.device)[None])  # (G, O, N_p)
    orders = points[torch.arange(count, device=points.device)[:, None, None], table]
    valid = torch.ones(count, total, dtype=torch.bool, device=points.device)
    valid[~closed.to(points.device), 2:] = False
    return orders, valid


def point_distances(pred: Tensor, orders: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """`(distance (N, G), best order (N, G))`: min over GT orders of the mean per-point L1 distance."""
    count, num_points = pred.shape[:2]
    gt_count, num_orders = orders.shape[:2]
    flat_pred = pred.reshape(count, num_points * 2)
    flat_orders = orders.reshape(gt_count * num_orders, num_points * 2)
    distance = torch.cdist(flat_pred, flat_orders, p=1.0) / num_points
    distance = distance.view(count, gt_count, num_orders)
    distance = distance.masked_fill(~valid[None], float("inf"))
    best, order = distance.min(dim=-1)
    return best, order


def focal_class_cost(logits: Tensor, gt_classes: Tensor, alpha: float, gamma: float) -> Tensor:
    """(N, G) Deformable DETR's focal classification cost."""
    prob = logits.sigmoid()
    eps = 1e-8
    negative = (1.0 - alpha) * prob.pow(gamma) * -(1.0 - prob + eps).log()
    positive = alpha * (1.0 - prob).pow(gamma) * -(prob + eps).log()
    return positive[:, gt_classes] - negative[:, gt_classes]


@torch.no_grad()
def one_to_many_match(logits: Tensor, points: Tensor, gt_classes: Tensor, gt_orders: Tensor, gt_valid: Tensor,
                      costs: MatchCosts, repeats: int) -> Match:
    """MapTRv2's one-to-many matching: the GT instances repeated `repeats` times, then one-to-one
    (Hungarian) to the queries, so each instance is the target of up to `repeats` queries. The
    returned `gt_index` is the instance's index in the unrepeated GT."""
    count = gt_classes.shape[0]
    if count == 0 or repeats < 1:
        return Match.empty()
    match = hungarian_match(logits, points, gt_classes.repeat(repeats), gt_orders.repeat(repeats, 1, 1, 1),
                            gt_valid.repeat(repeats, 1), costs)
    return Match(match.query_index, match.gt_index % count, match.order_index)


@torch.no_grad()
def hungarian_match(logits: Tensor, points: Tensor, gt_classes: Tensor, gt_orders: Tensor, gt_valid: Tensor,
                    costs: MatchCosts) -> Match:
    """One-to-one matching of N queries to G GT instances minimising the summed cost."""
    if logits.shape[0] == 0 or gt_classes.shape[0] == 0:
        return Match.empty()
    distance, order = point_distances(points, gt_orders, gt_valid)
    cost = costs.class_cost * focal_class_cost(logits, gt_classes, costs.focal_alpha, costs.focal_gamma)
    cost = cost + costs.points_cost * distance
    rows, cols = linear_sum_assignment(cost.double().cpu().numpy())
    rows = rows.astype(np.int64)
    cols = cols.astype(np.int64)
    return Match(rows, cols, order[rows, cols].cpu().numpy().astype(np.int64))
