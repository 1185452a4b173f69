"""G-mAP: the scene's merged global map against the rasterised global GT (paper Sec. 3.4, Alg. 1).

- Global GT (RasterGlobal): each GT track (class, gt_track_id) is drawn in the global frame, every
  frame's observation OR-ed into one mask; dividers and boundaries become K points by farthest
  point sampling of the mask's pixel centres.
- Polylines: CM[i, j] = mean over GT j's points of their exact distance to prediction i's
  polyline; Alg. 1 with tau_valid lets one prediction cover several GTs and ignores predictions
  farther than tau + tau_valid from every GT (unlabelled area).
- Ped crossings: predicted polygons drawn filled on the same grid; IoU with every GT mask;
  predictions by descending score take the free GT of highest IoU >= t.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import pyarrow as pa
import shapely
from numpy.typing import NDArray

from histrackmap.geometry.se3 import transform_points_2d
from histrackmap.metrics.ap import ranking
from histrackmap.metrics.chamfer import bbox_gap
from histrackmap.metrics.config import SHORT_CLASS, MetricsConfig, MetricsError
from histrackmap.metrics.inputs import SceneInputs
from histrackmap.metrics.raster_global import CropMask, draw_mask, farthest_point_sampling, mask_iou
from histrackmap.metrics.records import ClassRecords, MetricRecords
from histrackmap.types import MapClass

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
PED = int(MapClass.PED_CROSSING)


@dataclass(frozen=True, eq=False)
class GlobalGT:
    """One class's global GT instances: masks, and (lines) the FPS points of each."""

    track_ids: IntArray
    masks: list[CropMask]
    points: list[FloatArray]  # FPS points (dividers, boundaries); pixel centres unused for ped
    n_frames: IntArray  # frames that observe each instance
    first_frame: IntArray
    last_frame: IntArray


@dataclass(frozen=True, eq=False)
class GlobalPredictions:
    instance_ids: IntArray
    scores: FloatArray
    geometries: list  # shapely LineString (lines) or Polygon (ped crossings)


def global_gt(inputs: SceneInputs, config: MetricsConfig) -> list[GlobalGT]:
    """RasterGlobal per class, instances ordered by gt_track_id."""
    gt = inputs.gt
    if len(gt) and not gt.track_known.all():
        row = int(np.flatnonzero(~gt.track_known)[0])
        raise MetricsError(f"gt_instances: scene {inputs.scene_id}, row {row}: G-mAP needs gt_track_id "
                           f"(run the gt_tracks stage or histrackmap.metrics.track_ids.assign_gt_track_ids)")
    poses = inputs.pose_of(gt.frame_index)
    out = []
    for c in MapClass:
        rows = np.flatnonzero(gt.class_id == int(c))
        track_ids = np.unique(gt.track_id[rows])
        masks, points, frames = [], [], []
        for track in track_ids:
            members = rows[gt.track_id[rows] == track]
            frames.append(np.unique(gt.frame_index[members]))
            observations = [transform_points_2d(poses[r], gt.points[r]) for r in members]
            mask = draw_mask(observations, config.gmap_cell_m, filled=(c == MapClass.PED_CROSSING))
            masks.append(mask)
            points.append(np.zeros((0, 2)) if c == MapClass.PED_CROSSING
                          else farthest_point_sampling(mask.pixel_centres(), config.gmap_num_points))
        out.append(GlobalGT(track_ids.astype(np.int64), masks, points,
                            np.array([len(f) for f in frames], dtype=np.int64),
                            np.array([f[0] for f in frames], dtype=np.int64),
                            np.array([f[-1] for f in frames], dtype=np.int64)))
    return out


def global_predictions(global_map: pa.Table, scene_id: str) -> list[GlobalPredictions]:
    """The merge stage's output of one scene, per class, in table order."""
    scenes = set(global_map.column("scene_id").to_pylist())
    if scenes - {scene_id}:
        raise MetricsError(f"global_map: scene ids {sorted(scenes - {scene_id})} do not match scene {scene_id}")
    class_id = global_map.column("class_id").to_numpy().astype(np.int64)
    geoms = shapely.from_wkb(global_map.column("geometry").to_numpy(zero_copy_only=False))
    ids = global_map.column("instance_id").to_numpy().astype(np.int64)
    scores = global_map.column("score").to_numpy().astype(np.float64)
    out = []
    for c in MapClass:
        rows = np.flatnonzero(class_id == int(c))
        out.append(GlobalPredictions(ids[rows], scores[rows], list(geoms[rows])))
    return out


@numba.njit(cache=True)
def _directed_cost_kernel(q_x, q_y, q_offsets, v_x, v_y, v_offsets, pair_q, pair_v, cutoff, out):  # noqa: ANN001
    """Mean distance of point set q to polyline v for each pair; inf once it must exceed `cutoff`."""
    for k in range(pair_q.shape[0]):
        qs, qe = q_offsets[pair_q[k]], q_offsets[pair_q[k] + 1]
        vs, ve = v_offsets[pair_v[k]], v_offsets[pair_v[k] + 1]
        n = qe - qs
        total = 0.0
        value = 0.0
        for i in range(qs, qe):
            px = q_x[i]
            py = q_y[i]
            best = np.inf
            if ve - vs == 1:
                best = (px - v_x[vs]) ** 2 + (py - v_y[vs]) ** 2
            for s in range(vs, ve - 1):
                ax = v_x[s]
                ay = v_y[s]
                bx = v_x[s + 1] - ax
                by = v_y[s + 1] - ay
                length_sq = bx * bx + by * by
                t = 0.0
                if length_sq > 0.0:
                    t = ((px - ax) * bx + (py - ay) * by) / length_sq
                    t = min(1.0, max(0.0, t))
                dx = px - (ax + t * bx)
                dy = py - (ay + t * by)
                best = min(best, dx * dx + dy * dy)
            total += np.sqrt(best)
            if total / n > cutoff:
                value = np.inf
                break
        out[k] = value if value == np.inf else total / n


def directed_cost(gt_points: list[FloatArray], pred_lines: list[FloatArray], cutoff: float) -> FloatArray:
    """CM (P, G): mean over GT j's points of the exact point-to-polyline distance to prediction i;
    inf where it exceeds `cutoff` (boxes farther apart than `cutoff` are not evaluated)."""
    n_pred, n_gt = len(pred_lines), len(gt_points)
    cost = np.full((n_pred, n_gt), np.inf)
    real = [i for i, v in enumerate(pred_lines) if len(v)]  # an empty geometry is far from everything
    if not real or n_gt == 0:
        return cost
    if len(real) < n_pred:
        cost[real] = directed_cost(gt_points, [pred_lines[i] for i in real], cutoff)
        return cost
    q_counts = np.array([len(q) for q in gt_points], dtype=np.int64)
    v_counts = np.array([len(v) for v in pred_lines], dtype=np.int64)
    q_flat = np.concatenate(gt_points)
    v_flat = np.concatenate(pred_lines)
    q_off = np.concatenate([[0], np.cumsum(q_counts)])
    v_off = np.concatenate([[0], np.cumsum(v_counts)])
    q_box = np.array([np.r_[q.min(axis=0), q.max(axis=0)] for q in gt_points])
    v_box = np.array([np.r_[v.min(axis=0), v.max(axis=0)] for v in pred_lines])
    pair_v, pair_q = np.meshgrid(np.arange(n_pred), np.arange(n_gt), indexing="ij")
    pair_v, pair_q = pair_v.ravel(), pair_q.ravel()
    keep = bbox_gap(v_box[pair_v], q_box[pair_q]) <= cutoff
    pair_v, pair_q = pair_v[keep], pair_q[keep]
    values = np.empty(len(pair_v))
    _directed_cost_kernel(np.ascontiguousarray(q_flat[:, 0]), np.ascontiguousarray(q_flat[:, 1]), q_off,
                          np.ascontiguousarray(v_flat[:, 0]), np.ascontiguousarray(v_flat[:, 1]), v_off,
                          pair_q, pair_v, float(cutoff), values)
    cost[pair_v, pair_q] = values
    return cost


def global_instance_match(cost: FloatArray, scores: FloatArray, tau: float, tau_valid: float
                          ) -> tuple[FloatArray, FloatArray]:
    """Alg. 1 (Global_Instance_Match): TP counts (GTs newly covered) and valid FPs per prediction."""
    tp, fp, _ = _instance_match(cost, scores, tau, tau_valid)
    return tp, fp


def _instance_match(cost: FloatArray, scores: FloatArray, tau: float, tau_valid: float
                    ) -> tuple[FloatArray, FloatArray, IntArray]:
    """Alg. 1, also returning, per GT, the prediction that covered it (-1: missed)."""
    n_pred, n_gt = cost.shape
    tp = np.zeros(n_pred)
    fp = np.zeros(n_pred)
    owner = np.full(n_gt, -1, dtype=np.int64)
    if n_gt == 0:
        return tp, fp, owner
    nearest = cost.min(axis=1)
    for i in ranking(scores):
        if nearest[i] <= tau:
            newly = (cost[i] <= tau) & (owner < 0)
            tp[i] = np.count_nonzero(newly)
            owner[newly] = i
        elif nearest[i] <= tau + tau_valid:
            fp[i] = 1.0
    return tp, fp, owner


def polygon_match(iou: FloatArray, scores: FloatArray, threshold: float) -> tuple[FloatArray, FloatArray]:
    """Each prediction by descending score takes the free GT of highest IoU if that IoU >= t."""
    tp, fp, _ = _polygon_match(iou, scores, threshold)
    return tp, fp


def _polygon_match(iou: FloatArray, scores: FloatArray, threshold: float) -> tuple[FloatArray, FloatArray, IntArray]:
    """`polygon_match`, also returning, per GT, the prediction that took it (-1: missed)."""
    n_pred, n_gt = iou.shape
    tp = np.zeros(n_pred)
    fp = np.zeros(n_pred)
    owner = np.full(n_gt, -1, dtype=np.int64)
    for i in ranking(scores):
        candidates = np.where(owner < 0, iou[i], -1.0)
        j = int(np.argmax(candidates)) if n_gt else -1
        if j >= 0 and candidates[j] >= threshold:
            tp[i] = 1.0
            owner[j] = i
        else:
            fp[i] = 1.0
    return tp, fp, owner


def _polygon_mask(polygon, cell_m: float) -> CropMask:  # noqa: ANN001
    if polygon.is_empty:  # an empty prediction covers nothing: IoU 0 with every GT
        return CropMask(0, 0, np.zeros((1, 1), dtype=np.uint8), cell_m)
    exterior = shapely.get_coordinates(polygon.exterior)
    holes = [shapely.get_coordinates(ring) for ring in polygon.interiors]
    return draw_mask([exterior], cell_m, filled=True, holes=holes)


def _records(thresholds: tuple[float, ...], n_gt: int, pred: GlobalPredictions, tp: FloatArray,
             fp: FloatArray) -> ClassRecords:
    """Records of the predictions that count somewhere (TP = FP = 0 everywhere: dropped)."""
    keep = (tp + fp).sum(axis=1) > 0
    return ClassRecords.build(thresholds, n_gt, pred.scores[keep], tp[keep], fp[keep],
                              np.full(int(keep.sum()), -1), pred.instance_ids[keep])


@dataclass(frozen=True, eq=False)
class ClassMatch:
    """One class's G-mAP matching at every threshold: `tp` / `fp` (P, T) per prediction (rows of
    `pred`), `owner` (T, G): the prediction row that covered (lines) or took (crossings) GT j at
    threshold t, -1 where GT j is missed; `nearest` (P,): each prediction's smallest cost (lines,
    metres) or 1 - best IoU (crossings)."""

    gt: GlobalGT
    pred: GlobalPredictions
    thresholds: tuple[float, ...]
    tp: FloatArray
    fp: FloatArray
    owner: IntArray
    nearest: FloatArray

    def records(self) -> ClassRecords:
        return _records(self.thresholds, len(self.gt.track_ids), self.pred, self.tp, self.fp)


@dataclass(frozen=True, eq=False)
class GmapMatch:
    """A scene's G-mAP matching, per class (index = class id): what the records and the overlays
    (which prediction matched which GT, which GT was missed) are made of."""

    classes: tuple[ClassMatch, ClassMatch, ClassMatch]

    def records(self) -> MetricRecords:
        return MetricRecords("gmap", tuple(c.records() for c in self.classes))  # type: ignore[arg-type]


def gmap_match(inputs: SceneInputs, global_map: pa.Table, config: MetricsConfig) -> GmapMatch:
    """G-mAP matching of one scene (whole scene as one segment), at every threshold."""
    gts = global_gt(inputs, config)
    preds = global_predictions(global_map, inputs.scene_id)
    parts = []
    for c in MapClass:
        gt, pred = gts[int(c)], preds[int(c)]
        if c == MapClass.PED_CROSSING:
            thresholds = config.gmap_iou_thresholds
            pred_masks = [_polygon_mask(g, config.gmap_cell_m) for g in pred.geometries]
            iou = np.array([[mask_iou(p, g) for g in gt.masks] for p in pred_masks]).reshape(len(pred_masks),
                                                                                               len(gt.masks))
            columns = [_polygon_match(iou, pred.scores, t) for t in thresholds]
            nearest = 1.0 - (iou.max(axis=1) if iou.shape[1] else np.zeros(len(pred_masks)))
        else:
            thresholds = config.gmap_distance_thresholds_m
            lines = [shapely.get_coordinates(g) for g in pred.geometries]
            cost = directed_cost(gt.points, lines, max(thresholds) + config.gmap_tau_valid_m)
            columns = [_instance_match(cost, pred.scores, t, config.gmap_tau_valid_m) for t in thresholds]
            nearest = cost.min(axis=1) if cost.shape[1] else np.full(len(lines), np.inf)
        n_pred, width = len(pred.scores), len(thresholds)
        tp = np.stack([col[0] for col in columns], axis=1).reshape(n_pred, width)
        fp = np.stack([col[1] for col in columns], axis=1).reshape(n_pred, width)
        owner = np.stack([col[2] for col in columns]).reshape(width, len(gt.track_ids))
        parts.append(ClassMatch(gt, pred, tuple(thresholds), tp, fp, owner, np.asarray(nearest, dtype=np.float64)))
    return GmapMatch(tuple(parts))  # type: ignore[arg-type]


def gmap_records(inputs: SceneInputs, global_map: pa.Table, config: MetricsConfig) -> MetricRecords:
    """G-mAP records of one scene (whole scene as one segment)."""
    return gmap_match(inputs, global_map, config).records()


def global_counts(inputs: SceneInputs, global_map: pa.Table | None) -> dict[str, int]:
    """n_gt_<class> (global GT instances) and n_pred_<class> (global-map elements) for the scene report."""
    counts = {}
    for c in MapClass:
        rows = inputs.gt.class_id == int(c)
        counts[f"n_gt_{SHORT_CLASS[int(c)]}"] = int(len(np.unique(inputs.gt.track_id[rows])))
        n_pred = 0 if global_map is None else int(np.sum(global_map.column("class_id").to_numpy() == int(c)))
        counts[f"n_pred_{SHORT_CLASS[int(c)]}"] = n_pred
    return counts
