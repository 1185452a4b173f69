"""Track ids, in one place: GT and prediction ids for C-mAP (docs/metrics.md, C-mAP section;
MapTracker's tools/tracking), and which tracker gives a scene's predictions their ids.

Who calls what: the `gt_tracks` stage and the metrics assign GT ids (`assign_gt_track_ids`); the
`predict` stage resolves the ids of a predictor's table (`resolve_track_ids`: its own ids win, else
MapTracker's derivation or the history-map tracker), so the pipeline's `evaluate` derives none; the
metrics CLI's C-mAP derives them as MapTracker's tool does (`derived_prediction_track_ids`).

MapTracker's ids follow MapTracker's raster matching of map elements between frames:

- matching vectors: each polyline resampled to 20 points by arc length, normalised to the ROI as
  MapTracker's data pipeline does (GT: `(p - origin) / (roi + 1e-5)`, predictions:
  `(p - origin) / roi`), where origin is the ROI's lower-left corner. For GT the polyline is the
  stored (extracted) geometry, not the simplified eval GT: MapTracker's `match_config` resamples
  the extracted lines, and the reference's `points20` are exactly that;
- an earlier frame's vectors are moved into the current frame with
  `inv(L2G_t) @ L2G_prev` (z = 0, float32 afterwards, as MapTracker) and clamped to the ROI
  point by point;
- every instance is rasterised alone on a 200 x 100 canvas (pixel = truncation of the
  normalised coordinate times the canvas size): ped crossings as filled polygons (PIL, outline
  included), lines 3 px wide (OpenCV); a mask with fewer than 20 pixels is dilated with a 7 x 7
  ellipse;
- per class, IoU between all pairs of masks (one matrix product of the flattened masks), then the
  Hungarian assignment on -IoU (`scipy.optimize.linear_sum_assignment`).

GT (`assign_gt_track_ids`): consecutive frames only, a match needs IoU > 0.01; matched instances
keep their id, all others start a new one, a lost track never returns.

Predictions (`assign_prediction_track_ids`): rows with score > 0.4 only; each frame is matched
against each of the previous 5 frames (IoU > 0.001); nearest frame first, an instance takes the
first id offered that no instance of the frame holds yet; the rest start new tracks.

Ids are unique within a scene across classes (0, 1, ... in order of first appearance).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray
from PIL import Image, ImageDraw
from scipy.optimize import linear_sum_assignment

from data_specs.common import points_to_list, poses_to_numpy
from histrackmap.geometry.polyline import resample_polylines
from histrackmap.geometry.se3 import inverse_se3
from histrackmap.metrics.config import MetricsError
from histrackmap.types import CLASS_IDS, MapClass, Roi

if TYPE_CHECKING:  # the history-map tracker is imported where it runs
    from histrackmap.tracking import TrackerConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

CANVAS_SIZE = (200, 100)  # (width, height) in pixels
LINE_THICKNESS_PX = 3
SMALL_MASK_PX = 20
DILATE_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
MATCH_POINTS = 20
GT_NORMALISE_EPS = 1e-5  # MapTracker's VectorizeMap divides by (roi + 1e-5), its matcher multiplies by roi


@dataclass(frozen=True)
class PredictionTrackConfig:
    """MapTracker's `prepare_pred_tracks.py` defaults."""

    score_threshold: float = 0.4  # rows with score > this are tracked
    iou_threshold: float = 0.001  # a match needs IoU > this
    history_frames: int = 5  # matched against the previous 5 frames

    def __post_init__(self) -> None:
        if self.history_frames < 1:
            raise ValueError(f"history_frames must be >= 1, got {self.history_frames}")


GT_IOU_THRESHOLD = 0.01


# ---- geometry to masks ----------------------------------------------------------------------------
def normalised_vectors(polylines: Sequence[FloatArray], roi: Roi, *, eps: float) -> FloatArray:
    """(N, 20, 2) matching vectors in ROI-normalised coordinates (MapTracker's pipeline)."""
    origin, size = _origin_size(roi)
    if len(polylines) == 0:
        return np.zeros((0, MATCH_POINTS, 2))
    return (resample_polylines(list(polylines), MATCH_POINTS) - origin) / (size + eps)


def current_pixels(vectors: FloatArray, roi: Roi) -> FloatArray:
    """Canvas coordinates of a frame's own vectors (float64 path of MapTracker's matcher)."""
    origin, size = _origin_size(roi)
    metric = vectors * size + origin
    return np.asarray((metric - origin) / size * np.asarray(CANVAS_SIZE, dtype=np.float64), dtype=np.float64)


def moved_pixels(vectors: FloatArray, roi: Roi, curr_SE3_prev: FloatArray) -> FloatArray:
    """Canvas coordinates of an earlier frame's vectors moved into the current frame, clamped to the ROI.

    MapTracker: float64 transform with z = 0, then float32 for the normalising, clamping and
    scaling steps.
    """
    origin, size = _origin_size(roi)
    metric = vectors * size + origin
    homogeneous = np.concatenate([metric, np.zeros_like(metric[..., :1]), np.ones_like(metric[..., :1])], axis=-1)
    moved = np.einsum("lk,ijk->ijl", curr_SE3_prev, homogeneous).astype(np.float32)
    origin32, size32 = origin.astype(np.float32), size.astype(np.float32)
    normed = np.clip((moved[..., :2] - origin32) / size32, np.float32(0.0), np.float32(1.0))
    back = normed * size32 + origin32
    return (back - origin32) / size32 * np.asarray(CANVAS_SIZE, dtype=np.float32)


def rasterise(pixels: FloatArray, class_ids: IntArray) -> NDArray[np.uint8]:
    """(N, H, W) uint8 masks, one per instance: ped crossings filled, lines 3 px; small masks dilated."""
    width, height = CANVAS_SIZE
    masks = np.zeros((len(pixels), height, width), dtype=np.uint8)
    for i, (coords, cls) in enumerate(zip(pixels, class_ids)):
        if cls == MapClass.PED_CROSSING:
            masks[i] = _filled_polygon(coords)
        else:
            cv2.polylines(masks[i], [coords.astype(np.int32)], False, color=1, thickness=LINE_THICKNESS_PX)
    small = np.flatnonzero(masks.reshape(len(masks), -1).sum(axis=1) < SMALL_MASK_PX)
    for i in small:
        masks[i] = cv2.dilate(masks[i], DILATE_KERNEL, iterations=1)
    return masks


def mask_iou(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> FloatArray:
    """(N, M) IoU of two stacks of binary masks (0 where they do not overlap)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    fa = a.reshape(len(a), -1).astype(np.float32)
    fb = b.reshape(len(b), -1).astype(np.float32)
    inter = (fa @ fb.T).astype(np.float64)
    union = fa.sum(axis=1)[:, None] + fb.sum(axis=1)[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(inter > 0, inter / np.maximum(union, 1.0), 0.0)


def match_masks(prev: NDArray[np.uint8], curr: NDArray[np.uint8], iou_threshold: float) -> IntArray:
    """For each current mask, the matched earlier mask (-1: none). Hungarian on -IoU, IoU > threshold."""
    matched = np.full(len(curr), -1, dtype=np.int64)
    if len(prev) == 0 or len(curr) == 0:
        return matched
    iou = mask_iou(prev, curr)
    rows, cols = linear_sum_assignment(-iou)
    keep = iou[rows, cols] > iou_threshold
    matched[cols[keep]] = rows[keep]
    return matched


# ---- GT ------------------------------------------------------------------------------------------
def assign_gt_track_ids(frames: pa.Table, gt_instances: pa.Table, roi: Roi) -> pa.Table:
    """`gt_instances` with `gt_track_id` filled (consecutive-frame matching, docs/metrics.md)."""
    ids = np.full(gt_instances.num_rows, -1, dtype=np.int64)
    classes_all = gt_instances.column("class_id").to_numpy().astype(np.int64)
    for scene, rows in _scene_rows(gt_instances).items():
        frame_rows = _frame_rows(gt_instances, rows)
        l2g = _local2global(frames, scene, list(frame_rows))
        points = points_to_list(gt_instances.column("points").take(pa.array(rows)))
        classes = classes_all[rows]
        vectors = normalised_vectors(points, roi, eps=GT_NORMALISE_EPS)
        local = {r: k for k, r in enumerate(rows)}
        numbering = _Numbering()
        prev_ids: dict[int, IntArray] = {}
        prev_frame: int | None = None
        prev_vectors: dict[int, FloatArray] = {}
        for frame in sorted(l2g):
            idx = np.asarray([local[r] for r in frame_rows.get(frame, [])], dtype=np.int64)
            curr_SE3_prev = inverse_se3(l2g[frame]) @ l2g[prev_frame] if prev_frame is not None else None
            this_vectors, this_ids = {}, {}
            for cls in CLASS_IDS:
                members = idx[classes[idx] == cls] if len(idx) else idx
                vec = vectors[members]
                new = np.full(len(members), -1, dtype=np.int64)
                if curr_SE3_prev is not None and len(members) and len(prev_vectors.get(cls, ())):
                    moved = rasterise(moved_pixels(prev_vectors[cls], roi, curr_SE3_prev),
                                      np.full(len(prev_vectors[cls]), cls))
                    here = rasterise(current_pixels(vec, roi), np.full(len(members), cls))
                    match = match_masks(moved, here, GT_IOU_THRESHOLD)
                    new[match >= 0] = prev_ids[cls][match[match >= 0]]
                for j in np.flatnonzero(new < 0):
                    new[j] = numbering.new(cls)
                ids[np.asarray(rows)[members]] = new
                this_vectors[cls], this_ids[cls] = vec, new
            prev_vectors, prev_ids, prev_frame = this_vectors, this_ids, frame
    return _with_column(gt_instances, "gt_track_id", _compact(ids, gt_instances))


# ---- predictions -----------------------------------------------------------------------------------
def assign_prediction_track_ids(frames: pa.Table, predictions: pa.Table, roi: Roi,
                                config: PredictionTrackConfig = PredictionTrackConfig()) -> pa.Table:
    """`predictions` with `track_id` filled where it is null (docs/metrics.md, C-mAP section).

    Rows with score <= `config.score_threshold` take part in nothing and keep a null track_id
    (MapTracker drops them from C-mAP). Rows that already carry a track_id keep it, and other
    rows can inherit it through matching; new ids start above the scene's largest given id.
    """
    track = predictions.column("track_id")
    given = np.asarray(pc.fill_null(track, -1).to_numpy(zero_copy_only=False), dtype=np.int64)
    if track.null_count == 0:
        return predictions
    out = given.copy()
    scores = predictions.column("score").to_numpy().astype(np.float64)
    classes_all = predictions.column("class_id").to_numpy().astype(np.int64)
    for scene, scene_rows in _scene_rows(predictions).items():
        rows = np.asarray(scene_rows, dtype=np.int64)
        tracked = rows[scores[rows] > config.score_threshold]
        frame_rows = _frame_rows(predictions, tracked.tolist())
        l2g = _local2global(frames, scene, list(frame_rows))
        existing = given[rows][given[rows] >= 0]
        next_id = int(existing.max()) + 1 if len(existing) else 0
        history: list[tuple[int, dict[int, tuple[FloatArray, IntArray]]]] = []  # (frame, cls -> (vectors, ids))
        for frame in sorted(l2g):
            members = np.asarray(frame_rows.get(frame, []), dtype=np.int64)
            points = points_to_list(predictions.column("points").take(pa.array(members, type=pa.int64()))) \
                if len(members) else []
            vectors_all = normalised_vectors(points, roi, eps=0.0)
            curr_SE3_global = inverse_se3(l2g[frame])
            current: dict[int, tuple[FloatArray, IntArray]] = {}
            for cls in CLASS_IDS:
                sel = np.flatnonzero(classes_all[members] == cls) if len(members) else np.zeros(0, np.int64)
                cls_rows = members[sel]
                vec = vectors_all[sel]
                ids = given[cls_rows].copy()
                pending = np.flatnonzero(ids < 0)
                if len(pending):
                    here = rasterise(current_pixels(vec, roi), np.full(len(vec), cls))
                    taken = set(ids[ids >= 0].tolist())
                    for prev_frame, prev in reversed(history):  # nearest frame first
                        prev_vec, prev_ids = prev[cls]
                        if len(prev_vec) == 0:
                            continue
                        curr_SE3_prev = curr_SE3_global @ l2g[prev_frame]
                        moved = rasterise(moved_pixels(prev_vec, roi, curr_SE3_prev), np.full(len(prev_vec), cls))
                        match = match_masks(moved, here, config.iou_threshold)
                        for j in pending:
                            if ids[j] < 0 and match[j] >= 0:
                                candidate = int(prev_ids[match[j]])
                                if candidate not in taken:
                                    ids[j] = candidate
                                    taken.add(candidate)
                    for j in pending:
                        if ids[j] < 0:
                            ids[j] = next_id
                            next_id += 1
                out[cls_rows] = ids
                current[cls] = (vec, ids)
            history = (history + [(frame, current)])[-config.history_frames:]
    filled = pa.array(np.where(out >= 0, out, 0), type=pa.int64(), mask=out < 0)
    return _with_column(predictions, "track_id", filled)


def derived_prediction_track_ids(frames: pa.Table, predictions: pa.Table, roi: Roi,
                                 score_min: float) -> tuple[pa.Table, NDArray[np.int64]]:
    """C-mAP's tracks as MapTracker's prepare_pred_tracks + calculate_cmap make them, given ids ignored:
    `(the rows of score > score_min that got an id, their rows in predictions)`."""
    score = predictions.column("score").to_numpy().astype(np.float64)
    rows = np.flatnonzero(score > score_min)
    subset = predictions.take(pa.array(rows))
    subset = subset.set_column(subset.schema.get_field_index("track_id"), "track_id",
                               pa.nulls(subset.num_rows, pa.int64()))
    tracked = assign_prediction_track_ids(frames, subset, roi)
    if tracked.num_rows != subset.num_rows:
        raise MetricsError("assign_prediction_track_ids changed the number of rows")
    known = pc.is_valid(tracked.column("track_id")).to_numpy(zero_copy_only=False)
    return tracked.filter(pa.array(known)), rows[known]


# ---- the predict stage's trackers ------------------------------------------------------------------
MAPTRACKER = "maptracker"
HISTORY_MAP = "history-map"
TRACKERS = (MAPTRACKER, HISTORY_MAP)
FROM_SOURCE = "source"
UNTRACKED = "none"


def check_tracker(tracker: str | None) -> None:
    if tracker is not None and tracker not in TRACKERS:
        raise ValueError(f"unknown tracker {tracker!r} (known: {', '.join(TRACKERS)})")


def resolve_track_ids(frames: pa.Table, predictions: pa.Table, tracker: str | None, *, roi: Roi,
                      history_map: TrackerConfig | None = None) -> tuple[pa.Table, str]:
    """`(predictions with ids resolved, how)`; `how` is "source", "maptracker", "history-map" or "none".

    Rules (data_specs.predictions: a null `track_id` is an untracked detection; every row is kept,
    in its order): the source's own ids win (any row with an id: the table as given, whatever
    `tracker`); otherwise "maptracker" (the default for replayed files) tracks the rows of score >
    0.4 as MapTracker's C-mAP tool does, so the metrics CLI gives the same numbers; "history-map"
    runs our tracker (`histrackmap.tracking.track_scene`, `history_map`'s settings, defaults when
    None) on the rows at or above its thresholds; None leaves the ids null. `roi`: MapTracker's canvas.
    """
    check_tracker(tracker)
    track = predictions.column("track_id")
    if predictions.num_rows and track.null_count < predictions.num_rows:
        return predictions, FROM_SOURCE
    if tracker is None or predictions.num_rows == 0:
        return predictions, UNTRACKED if tracker is None else tracker
    if tracker == MAPTRACKER:
        tracked = assign_prediction_track_ids(frames, predictions, roi)
    else:
        from histrackmap.tracking import TrackerConfig, track_scene

        config = dataclasses.replace(history_map or TrackerConfig(), keep_untracked=True)
        tracked = track_scene(frames, predictions, config)
    if tracked.num_rows != predictions.num_rows:
        raise RuntimeError(f"the {tracker} tracker changed the number of rows ({predictions.num_rows} -> "
                           f"{tracked.num_rows})")
    return tracked, tracker


# ---- helpers --------------------------------------------------------------------------------------
class _Numbering:
    """Per-class track counters (MapTracker), made scene-unique later by `_compact`."""

    def __init__(self) -> None:
        self._next = {cls: 0 for cls in CLASS_IDS}

    def new(self, cls: int) -> int:
        value = self._next[cls]
        self._next[cls] += 1
        return value * len(CLASS_IDS) + cls  # distinct across classes


def _compact(ids: IntArray, table: pa.Table) -> pa.Array:
    """Renumber per scene 0, 1, ... in order of first appearance (rows in table order)."""
    out = np.zeros(len(ids), dtype=np.int64)
    scene = table.column("scene_id").to_numpy(zero_copy_only=False)
    for name in np.unique(scene):
        rows = np.flatnonzero(scene == name)
        _, first, inverse = np.unique(ids[rows], return_index=True, return_inverse=True)
        rank = np.empty(len(first), dtype=np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(len(first))
        out[rows] = rank[inverse]
    return pa.array(out, type=pa.int64())


def _origin_size(roi: Roi) -> tuple[FloatArray, FloatArray]:
    return (np.array([-roi.half_x_m, -roi.half_y_m]), np.array([roi.x_extent_m, roi.y_extent_m]))


def _filled_polygon(coords: FloatArray) -> NDArray[np.uint8]:
    width, height = CANVAS_SIZE
    image = Image.new("L", (width, height), 0)
    vertices = [(float(x), float(y)) for x, y in coords]
    if not (coords[0] == coords[-1]).all():
        vertices.append(vertices[0])
    ImageDraw.Draw(image).polygon(vertices, outline=1, fill=1)
    return np.asarray(image, dtype=np.uint8)


def _scene_rows(table: pa.Table) -> dict[str, list[int]]:
    scene = table.column("scene_id").to_numpy(zero_copy_only=False)
    out: dict[str, list[int]] = {}
    for i, name in enumerate(scene.tolist()):
        out.setdefault(name, []).append(i)
    return out


def _frame_rows(table: pa.Table, rows: list[int]) -> dict[int, list[int]]:
    frame = table.column("frame_index").to_numpy()
    out: dict[int, list[int]] = {}
    for r in rows:
        out.setdefault(int(frame[r]), []).append(r)
    return out


def _local2global(frames: pa.Table, scene: str, instance_frames: Sequence[int] = ()) -> dict[int, FloatArray]:
    """frame_index -> local2global of the scene; every frame an instance names must be there."""
    sub = frames.filter(pc.equal(frames.column("scene_id"), scene))
    poses = poses_to_numpy(sub.column("local2global"))
    out = {int(f): poses[i] for i, f in enumerate(sub.column("frame_index").to_pylist())}
    unknown = sorted(set(instance_frames) - set(out))
    if unknown:
        raise ValueError(f"scene {scene}: frame_index {unknown[0]} of the instances is not in the frames table")
    return out


def _with_column(table: pa.Table, name: str, values: pa.Array) -> pa.Table:
    index = table.schema.get_field_index(name)
    field = table.schema.field(name)
    return table.set_column(index, pa.field(name, pa.int64(), nullable=True, metadata=field.metadata), values)
