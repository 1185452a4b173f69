"""Per-frame training loss (MapTracker's, without its transformation loss).

Assignment of queries to GT instances, per frame:

- a track query follows the GT instance whose `gt_track_id` its track carries; if that instance is
  not in this frame (it vanished), the track query is trained towards "no object";
- the detection queries are Hungarian-matched (`matcher.hungarian_match`) to the GT instances no
  track query follows; this is redone for every decoder layer (auxiliary losses, DETR);
- `track_gate` > 0 (issue 25, not MapTracker): a track query whose last-layer points are farther than
  the gate from its GT instance (the matcher's point distance: mean per-point L1, ROI-normalised; 0.05
  is ~1.5 m along x, ~3 m along y for 60 x 30 m) does not follow it this frame: it is trained towards
  "no object" and the instance is free for a detection query. A followed track is trained to a high
  score whatever its geometry; the gate ties a track's score to its geometry as matching does for
  detections (a drifted track ends, the instance is re-detected).

Terms (weights from docs/model.md / MapTracker):

- classification: sigmoid focal loss (alpha 0.25, gamma 2) over all queries and classes, one-hot
  targets for assigned queries, weight 5.0;
- points: mean per-point L1 (`|du| + |dv|`, ROI-normalised) to the best equivalent GT order,
  weight 50.0;
- both summed over decoder layers and divided by the number of GT instances (at least 1);
- one-to-many (MapTRv2's hybrid matching, when the decoder has `aux_queries`): the same two terms for
  the auxiliary query group, matched to the GT repeated K times, normalised by K x #GT, weight 1.0;
- denoising groups (when the decoder ran them, `ModelConfig.denoise_groups`): each denoising query's
  points (L1) against the GT order it was noised from and its class (focal, one-hot of the instance's
  class, over the denoising queries only) per layer, weighted as the main terms, normalised by the
  number of denoising queries, weight `denoise_weight`;
- dense line head (when the decoder seeds queries, `ModelConfig.seed_per_class`): the segmentation
  loss's focal + dice terms on its (3, H, W) logits against the GT raster max-pooled to the BEV grid,
  weight `dense_weight`;
- BEV segmentation (stage 1, and kept later): sigmoid focal loss (mean over pixels) weight 10.0 and
  dice loss weight 1.0 on the seg head's logits.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor

from histrackmap.model.decoder import DecoderOutput
from histrackmap.training.matcher import (Match, MatchCosts, equivalent_orders, hungarian_match, one_to_many_match,
                                      point_distances)
from histrackmap.training.targets import FrameTargets


@dataclass(frozen=True)
class LossConfig:
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    class_weight: float = 5.0
    points_weight: float = 50.0
    seg_focal_weight: float = 10.0
    seg_dice_weight: float = 1.0
    match_class_cost: float = 5.0
    match_points_cost: float = 50.0
    aux_weight: float = 1.0  # the one-to-many group's loss (MapTRv2's lambda), when the decoder has one
    denoise_weight: float = 1.0  # the denoising groups' loss, when the decoder ran them
    dense_weight: float = 1.0  # the seeding dense head's loss, when the decoder has one
    track_gate: float = 0.0  # > 0: a track query farther than this (last layer's point distance) from its GT lets it go
    use_vector_loss: bool = True  # False in stage 1 (BEV pre-training: segmentation only)
    use_seg_loss: bool = True

    @property
    def costs(self) -> MatchCosts:
        return MatchCosts(self.match_class_cost, self.match_points_cost, self.focal_alpha, self.focal_gamma)


@dataclass(frozen=True)
class FrameLoss:
    total: Tensor
    parts: dict[str, float]  # detached values for logging
    assignment: Match  # last layer: query index (all queries) <-> GT index


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """Element-wise focal loss (RetinaNet), not reduced."""
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1.0 - prob) * (1.0 - targets)
    alpha_t = alpha * targets + (1.0 - alpha) * (1.0 - targets)
    return alpha_t * (1.0 - p_t).pow(gamma) * ce


def dice_loss(logits: Tensor, targets: Tensor) -> Tensor:
    """Mean over classes of `1 - (2 |p t| + 1) / (|p| + |t| + 1)`; (K, H, W) inputs."""
    prob = logits.sigmoid().flatten(1)
    flat = targets.flatten(1)
    numerator = 2.0 * (prob * flat).sum(1) + 1.0
    denominator = prob.sum(1) + flat.sum(1) + 1.0
    return (1.0 - numerator / denominator).mean()


def track_assignment(track_gt_ids: NDArray[np.int64], targets: FrameTargets) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(track rows, GT indices) of the track queries whose GT instance is in this frame."""
    if len(track_gt_ids) == 0 or len(targets) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    known = targets.track_ids >= 0
    lookup = {int(g): k for k, g in enumerate(targets.track_ids) if known[k]}
    pairs = [(row, lookup[int(g)]) for row, g in enumerate(track_gt_ids) if g >= 0 and int(g) in lookup]
    if not pairs:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    rows, gts = zip(*pairs)
    return np.asarray(rows, dtype=np.int64), np.asarray(gts, dtype=np.int64)


def gate_tracks(points: Tensor, num_detection: int, track_rows: NDArray[np.int64], track_gts: NDArray[np.int64],
                orders: Tensor, valid: Tensor, gate: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The (track row, GT) pairs whose track points (`points`: one layer's, all queries) are within
    `gate` (the matcher's point distance) of their GT instance."""
    if len(track_rows) == 0:
        return track_rows, track_gts
    with torch.no_grad():
        rows = torch.as_tensor(num_detection + track_rows, device=points.device)
        gts = torch.as_tensor(track_gts, device=points.device)
        distance, _ = point_distances(points[rows].detach(), orders[gts], valid[gts])
        close = (distance.diagonal() <= gate).cpu().numpy()
    return track_rows[close], track_gts[close]


def assign_layer(logits: Tensor, points: Tensor, num_detection: int, track_rows: NDArray[np.int64],
                 track_gts: NDArray[np.int64], targets: FrameTargets, orders: Tensor, valid: Tensor,
                 costs: MatchCosts) -> Match:
    """Assignment of one decoder layer's queries (detection first, then tracks) to GT instances."""
    free = np.setdiff1d(np.arange(len(targets)), track_gts)
    free_index = torch.as_tensor(free, dtype=torch.long, device=logits.device)
    det = hungarian_match(logits[:num_detection], points[:num_detection], targets.class_ids[free_index],
                          orders[free_index], valid[free_index], costs)
    det_gts = free[det.gt_index]
    query_index = np.concatenate([det.query_index, num_detection + track_rows])
    gt_index = np.concatenate([det_gts, track_gts])
    if len(track_rows):
        with torch.no_grad():
            track_points = points[torch.as_tensor(num_detection + track_rows, device=points.device)]
            gts = torch.as_tensor(track_gts, device=points.device)
            _, order = point_distances(track_points, orders[gts], valid[gts])
            track_orders = order[torch.arange(len(track_rows)), torch.arange(len(track_rows))].cpu().numpy()
    else:
        track_orders = np.zeros(0, dtype=np.int64)
    return Match(query_index.astype(np.int64), gt_index.astype(np.int64),
                 np.concatenate([det.order_index, track_orders]).astype(np.int64))


def vector_loss(decoder: DecoderOutput, num_detection: int, track_gt_ids: NDArray[np.int64], targets: FrameTargets,
                config: LossConfig) -> tuple[Tensor, Tensor, Match]:
    """(class loss, point loss, last-layer assignment), summed over layers, normalised by #GT."""
    orders, valid = equivalent_orders(targets.points, targets.closed)
    track_rows, track_gts = track_assignment(track_gt_ids, targets)
    if config.track_gate > 0:
        track_rows, track_gts = gate_tracks(decoder.points[-1], num_detection, track_rows, track_gts, orders, valid,
                                            config.track_gate)
    normaliser = max(1.0, float(len(targets)))
    class_total = decoder.logits.new_zeros(())
    point_total = decoder.logits.new_zeros(())
    match = Match.empty()

    def assign(logits: Tensor, points: Tensor) -> Match:
        return assign_layer(logits, points, num_detection, track_rows, track_gts, targets, orders, valid, config.costs)

    for focal, point, match in per_layer_terms(decoder.logits, decoder.points, assign, targets, orders, config):
        class_total, point_total = class_total + focal, point_total + point
    return class_total / normaliser, point_total / normaliser, match


def per_layer_terms(layer_logits: Tensor, layer_points: Tensor, assign: Callable[[Tensor, Tensor], Match],
                    targets: FrameTargets, orders: Tensor, config: LossConfig) -> Iterator[tuple[Tensor, Tensor, Match]]:
    """Per decoder layer (`layer_logits` / `layer_points`: (L, N, ...)), its `(focal, point, match)`:
    the layer's queries assigned by `assign` and its `layer_terms` under that assignment. The main
    queries (`vector_loss`) and the one-to-many group (`aux_loss`) differ only in `assign`."""
    for logits, points in zip(layer_logits, layer_points):
        match = assign(logits, points)
        focal, point = layer_terms(logits, points, match, targets, orders, config)
        yield focal, point, match


def layer_terms(logits: Tensor, points: Tensor, match: Match, targets: FrameTargets, orders: Tensor,
                config: LossConfig) -> tuple[Tensor, Tensor]:
    """One decoder layer's unnormalised, unweighted terms under `match`: the focal loss summed over
    all queries and classes (one-hot targets for the matched queries) and the matched queries'
    summed mean per-point L1 distance to their GT order."""
    onehot = torch.zeros_like(logits)
    point_sum = logits.new_zeros(())
    if len(match):
        query_index = torch.as_tensor(match.query_index, device=logits.device)
        gt_index = torch.as_tensor(match.gt_index, device=logits.device)
        onehot[query_index, targets.class_ids[gt_index]] = 1.0
        target_points = orders[gt_index, torch.as_tensor(match.order_index, device=logits.device)]
        point_sum = (points[query_index] - target_points).abs().sum(-1).mean(-1).sum()
    return sigmoid_focal_loss(logits, onehot, config.focal_alpha, config.focal_gamma).sum(), point_sum


def aux_loss(decoder: DecoderOutput, targets: FrameTargets, repeats: int, config: LossConfig) -> Tensor:
    """The one-to-many group's (class + points) loss, weighted as the main one, summed over layers and
    normalised by the number of repeated GT instances (MapTRv2)."""
    if decoder.aux_logits is None or decoder.aux_points is None:
        return decoder.logits.new_zeros(())
    orders, valid = equivalent_orders(targets.points, targets.closed)
    normaliser = max(1.0, float(len(targets) * repeats))
    total = decoder.aux_logits.new_zeros(())

    def assign(logits: Tensor, points: Tensor) -> Match:
        return one_to_many_match(logits, points, targets.class_ids, orders, valid, config.costs, repeats)

    for focal, point, _ in per_layer_terms(decoder.aux_logits, decoder.aux_points, assign, targets, orders, config):
        total = total + config.class_weight * focal + config.points_weight * point
    return total / normaliser


def frame_loss(decoder: DecoderOutput, seg_logits: Tensor | None, num_detection: int,
               track_gt_ids: NDArray[np.int64], targets: FrameTargets, config: LossConfig, *,
               aux_repeats: int = 6) -> FrameLoss:
    """The weighted loss of one frame (`aux_repeats`: K of the one-to-many group, when the decoder ran one)."""
    total = decoder.logits.new_zeros(())
    parts: dict[str, float] = {}
    match = Match.empty()
    if config.use_vector_loss:
        class_loss, point_loss, match = vector_loss(decoder, num_detection, track_gt_ids, targets, config)
        total = total + config.class_weight * class_loss + config.points_weight * point_loss
        parts["class"] = float(class_loss.detach())
        parts["points"] = float(point_loss.detach())
        if decoder.aux_logits is not None:
            one_to_many = aux_loss(decoder, targets, aux_repeats, config)
            total = total + config.aux_weight * one_to_many
            parts["aux"] = float(one_to_many.detach())
        if decoder.dn_logits is not None:
            denoised = denoise_loss(decoder, targets, config)
            total = total + config.denoise_weight * denoised
            parts["denoise"] = float(denoised.detach())
        if decoder.dense_logits is not None:
            dense = dense_loss(decoder.dense_logits, targets.seg, config)
            total = total + config.dense_weight * dense
            parts["dense"] = float(dense.detach())
    else:
        orders, valid = equivalent_orders(targets.points, targets.closed)
        track_rows, track_gts = track_assignment(track_gt_ids, targets)
        match = assign_layer(decoder.logits[-1].detach(), decoder.points[-1].detach(), num_detection, track_rows,
                             track_gts, targets, orders, valid, config.costs)
    if config.use_seg_loss and seg_logits is not None:
        seg_total, seg_parts = seg_loss(seg_logits, targets.seg, config)
        total = total + seg_total
        parts.update(seg_parts)
    parts["total"] = float(total.detach())
    return FrameLoss(total=total, parts=parts, assignment=match)


def denoise_loss(decoder: DecoderOutput, targets: FrameTargets, config: LossConfig) -> Tensor:
    """The denoising queries' (class + points) loss, summed over layers, normalised by their number:
    query k reconstructs GT `dn_gt_index[k]` in the point order it was noised from, no matching."""
    if decoder.dn_logits is None or decoder.dn_points is None or decoder.dn_gt_index is None:
        return decoder.logits.new_zeros(())
    gt_index = decoder.dn_gt_index.cpu().numpy().astype(np.int64)
    count = len(gt_index)
    match = Match(np.arange(count, dtype=np.int64), gt_index, np.zeros(count, dtype=np.int64))
    given = targets.points[:, None]  # (G, 1, N_p, 2): the order the noise was added to
    total = decoder.dn_logits.new_zeros(())
    for logits, points in zip(decoder.dn_logits, decoder.dn_points):
        focal, point = layer_terms(logits, points, match, targets, given, config)
        total = total + config.class_weight * focal + config.points_weight * point
    return total / max(1.0, float(count))


def dense_loss(dense_logits: Tensor, seg_targets: Tensor, config: LossConfig) -> Tensor:
    """The seeding dense head's loss: `seg_loss`'s terms against the (3, 2H, 2W) GT raster max-pooled
    to the head's (3, H, W) grid (a cell is a line cell when any of its 2 x 2 raster cells is)."""
    target = F.adaptive_max_pool2d(seg_targets[None], tuple(dense_logits.shape[-2:]))[0]
    return seg_loss(dense_logits, target, config)[0]


def seg_loss(seg_logits: Tensor, seg_targets: Tensor, config: LossConfig) -> tuple[Tensor, dict[str, float]]:
    """The weighted BEV segmentation loss (focal + dice) and its parts."""
    focal = sigmoid_focal_loss(seg_logits, seg_targets, config.focal_alpha, config.focal_gamma).mean()
    dice = dice_loss(seg_logits, seg_targets)
    total = config.seg_focal_weight * focal + config.seg_dice_weight * dice
    return total, {"seg_focal": float(focal.detach()), "seg_dice": float(dice.detach()), "total": float(total.detach())}
