"""The `simulate` predictor: a seeded perception simulator built from the ground truth.

It exists to test and benchmark the stages after `predict` at scale (docs/pipeline.md); it is never the
default and reports say `predictor=simulate`. Per GT instance and frame: resample to `num_points`
by arc length, maybe drop it, maybe truncate it (open polylines), shift it, jitter every point,
score it; per frame add Poisson false positives; per track switch ids now and then.

**Common random numbers.** Every random draw is made whatever the knob values, in a fixed order,
from a generator seeded by (`seed`, scene id). So for one seed, raising a knob degrades the *same*
draws further: the dropped set grows, point errors scale, more false positives are added to the
same ones. Degradation is monotone in every knob by construction, which is what lets tests and
benchmarks compare noise levels with one fixed seed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray
from scipy.stats import poisson

from data_specs import gt_instances as gt_spec
from data_specs.common import points_to_list
from histrackmap.geometry.polyline import resample_polylines
from histrackmap.predictors.base import (PredictorError, SceneInputs, ScenePredictions, check_scene_predictions,
                                         scene_of)
from histrackmap.predictors.tables import predictions_table
from histrackmap.tracking.scene import scene_seed
from histrackmap.types import ROI_60X30, MapClass, Roi

_DENSE_STEPS = 10  # dense resampling: (num_points - 1) * 10 + 1 points, so untruncated output is exact


@dataclass(frozen=True)
class SimulateConfig:
    """Every knob of the simulator (all zero: the GT itself, resampled, with score `tp_score`)."""

    seed: int = 0
    num_points: int = 20
    point_sigma_m: float = 0.0  # Gaussian noise per point and axis
    offset_sigma_m: float = 0.0  # Gaussian shift per instance and axis
    drop_prob: float = 0.0  # each GT instance in each frame is missed with this probability
    truncate_prob: float = 0.0  # an open polyline is cut short with this probability ...
    truncate_max_fraction: float = 0.5  # ... by up to this fraction of its length, from one end
    fp_per_frame: float = 0.0  # mean number of false positives per frame (Poisson)
    max_fp_per_frame: int = 32
    fp_length_m: tuple[float, float] = (4.0, 20.0)
    tp_score: float = 0.9
    fp_score: float = 0.45
    score_sigma: float = 0.0  # Gaussian noise on every score (clipped to [0.01, 1])
    id_switch_prob: float = 0.0  # per track and frame: the track takes a new id from this frame on
    emit_track_ids: bool = True  # False: every track_id null (the tracker assigns them)
    roi: Roi = ROI_60X30  # where false positives are placed

    def __post_init__(self) -> None:
        for name in ("drop_prob", "truncate_prob", "truncate_max_fraction", "id_switch_prob", "tp_score", "fp_score"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"SimulateConfig.{name} must be in [0, 1], got {value}")
        for name in ("point_sigma_m", "offset_sigma_m", "fp_per_frame", "score_sigma"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"SimulateConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.num_points < 2:
            raise ValueError(f"SimulateConfig.num_points must be >= 2, got {self.num_points}")
        if self.max_fp_per_frame < 0:
            raise ValueError(f"SimulateConfig.max_fp_per_frame must be >= 0, got {self.max_fp_per_frame}")
        low, high = self.fp_length_m
        if not 0.0 < low <= high:
            raise ValueError(f"SimulateConfig.fp_length_m must be 0 < min <= max, got {self.fp_length_m}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (artifact manifest, cache key)."""
        out = asdict(self)
        out["fp_length_m"] = list(self.fp_length_m)
        out["roi"] = {"x_extent_m": self.roi.x_extent_m, "y_extent_m": self.roi.y_extent_m}
        return out


NOISE_LEVELS: dict[int, dict[str, float]] = {
    0: {},
    1: dict(point_sigma_m=0.1, offset_sigma_m=0.05, drop_prob=0.05, truncate_prob=0.05, fp_per_frame=0.5,
            score_sigma=0.05, id_switch_prob=0.01),
    2: dict(point_sigma_m=0.25, offset_sigma_m=0.15, drop_prob=0.15, truncate_prob=0.15, fp_per_frame=2.0,
            score_sigma=0.1, id_switch_prob=0.03),
    3: dict(point_sigma_m=0.5, offset_sigma_m=0.3, drop_prob=0.3, truncate_prob=0.3, fp_per_frame=5.0,
            score_sigma=0.15, id_switch_prob=0.08),
}
"""Presets used by tests and benchmarks: level 0 is the GT itself, each level degrades every knob."""


def noise_level(level: int, *, seed: int = 0, emit_track_ids: bool = True, roi: Roi | None = None) -> SimulateConfig:
    """The `SimulateConfig` of noise level 0..3 (`NOISE_LEVELS`)."""
    if level not in NOISE_LEVELS:
        raise ValueError(f"noise level must be one of {sorted(NOISE_LEVELS)}, got {level}")
    return SimulateConfig(seed=seed, emit_track_ids=emit_track_ids, roi=roi or ROI_60X30, **NOISE_LEVELS[level])


def simulate_scene(frames: pa.Table, gt_instances: pa.Table, config: SimulateConfig) -> pa.Table:
    """Predictions of one scene simulated from its GT (`gt_instances`, `gt_track_id` used when filled)."""
    dataset, scene_id = scene_of(frames)
    gt = gt_spec.validate(gt_instances)
    if len(gt):
        other = set(pc.unique(gt.column("scene_id")).to_pylist()) - {scene_id}
        if other:
            raise PredictorError(f"simulate: gt_instances of scene(s) {sorted(other)[:3]} given with frames of {scene_id}")
    frame_numbers = np.sort(frames.column("frame_index").to_numpy().astype(np.int64))
    gt_frames = gt.column("frame_index").to_numpy().astype(np.int64)
    unknown = np.setdiff1d(gt_frames, frame_numbers)
    if len(unknown):
        raise PredictorError(f"simulate: scene {scene_id}: gt_instances.frame_index {int(unknown[0])} is not a frame")

    rng = np.random.default_rng(scene_seed(config.seed, scene_id))
    true_rows = _true_positives(gt, config, rng)
    fp_rows = _false_positives(frame_numbers, config, rng, first_id=true_rows["next_id"])
    frame_index = np.concatenate([true_rows["frame"], fp_rows["frame"]])
    order = np.argsort(frame_index, kind="stable")
    polylines = list(true_rows["points"]) + list(fp_rows["points"])
    track_ids: list[int | None] = list(true_rows["track"]) + list(fp_rows["track"])
    if not config.emit_track_ids:
        track_ids = [None] * len(track_ids)
    table = predictions_table(
        dataset, scene_id, frame_index[order],
        np.concatenate([true_rows["class"], fp_rows["class"]])[order],
        np.concatenate([true_rows["score"], fp_rows["score"]])[order],
        [polylines[i] for i in order], [track_ids[i] for i in order])
    return check_scene_predictions(table, frames)


def _true_positives(gt: pa.Table, config: SimulateConfig, rng: np.random.Generator) -> dict[str, Any]:
    count, n_points = len(gt), config.num_points
    # Every draw, whatever the knobs (common random numbers).
    u_drop = rng.random(count)
    z_offset = rng.standard_normal((count, 2))
    z_points = rng.standard_normal((count, n_points, 2))
    u_truncate, v_truncate, u_end = rng.random(count), rng.random(count), rng.random(count)
    z_score = rng.standard_normal(count)
    u_switch = rng.random(count)

    classes = gt.column("class_id").to_numpy().astype(np.int8)
    frame = gt.column("frame_index").to_numpy().astype(np.int64)
    closed = classes == int(MapClass.PED_CROSSING)
    dense_count = (n_points - 1) * _DENSE_STEPS + 1
    dense = resample_polylines(points_to_list(gt.column("points")), dense_count) if count else np.zeros((0, dense_count, 2))

    cut = np.where((u_truncate < config.truncate_prob) & ~closed, config.truncate_max_fraction * v_truncate, 0.0)
    start = np.where(u_end < 0.5, cut, 0.0)
    stop = 1.0 - np.where(u_end < 0.5, 0.0, cut)
    positions = (start[:, None] + (stop - start)[:, None] * np.linspace(0.0, 1.0, n_points)[None]) * (dense_count - 1)
    low = np.clip(np.floor(positions).astype(np.int64), 0, dense_count - 1)
    high = np.minimum(low + 1, dense_count - 1)
    weight = (positions - low)[..., None]
    rows = np.arange(count)[:, None]
    points = dense[rows, low] * (1.0 - weight) + dense[rows, high] * weight
    points = points + config.offset_sigma_m * z_offset[:, None, :] + config.point_sigma_m * z_points
    points[closed, -1] = points[closed, 0]  # crossings stay closed

    scores = np.clip(config.tp_score + config.score_sigma * z_score, 0.01, 1.0)
    track = _switched_track_ids(gt, frame, u_switch < config.id_switch_prob)
    keep = u_drop >= config.drop_prob
    known = [t for t in track if t is not None]
    return {"frame": frame[keep], "class": classes[keep], "score": scores[keep], "points": points[keep],
            "track": [track[i] for i in np.flatnonzero(keep)], "next_id": (max(known) + 1) if known else 0}


def _switched_track_ids(gt: pa.Table, frame: NDArray[np.int64], switch: NDArray[np.bool_]) -> list[int | None]:
    """Track id per GT row: its gt_track_id, renumbered after every id switch of that track."""
    gt_ids = gt.column("gt_track_id")
    known = ~pc.is_null(gt_ids).to_numpy(zero_copy_only=False)
    ids = pc.fill_null(gt_ids, -1).to_numpy().astype(np.int64)
    out: list[int | None] = [None] * len(gt)
    if not known.any():
        return out
    stride = int(ids[known].max()) + 1
    rows = np.flatnonzero(known)
    rows = rows[np.lexsort((frame[rows], ids[rows]))]  # by track, then by frame
    switches = switch[rows].astype(np.int64)
    track_sorted = ids[rows]
    # Switches counted per track, cumulative over its frames (a switch takes effect at its frame).
    cumulative = np.cumsum(switches)
    first_of_track = np.r_[True, track_sorted[1:] != track_sorted[:-1]]
    before_track = np.maximum.accumulate(np.where(first_of_track, cumulative - switches, 0))
    generation = cumulative - before_track
    for row, value in zip(rows.tolist(), (generation * stride + track_sorted).tolist()):
        out[row] = int(value)
    return out


def _false_positives(frame_numbers: NDArray[np.int64], config: SimulateConfig, rng: np.random.Generator,
                     first_id: int) -> dict[str, Any]:
    n_frames, slots, n_points = len(frame_numbers), config.max_fp_per_frame, config.num_points
    u_count = rng.random(n_frames)
    u_class = rng.random((n_frames, slots))
    u_centre = rng.random((n_frames, slots, 2))
    u_heading, u_length = rng.random((n_frames, slots)), rng.random((n_frames, slots))
    z_bend, z_score = rng.standard_normal((n_frames, slots)), rng.standard_normal((n_frames, slots))
    z_points = rng.standard_normal((n_frames, slots, n_points, 2))

    counts = np.zeros(n_frames, dtype=np.int64)
    if config.fp_per_frame > 0:
        counts = np.minimum(poisson.ppf(u_count, config.fp_per_frame).astype(np.int64), slots)
    used = np.arange(slots)[None, :] < counts[:, None]  # the first `count` slots of each frame
    half = np.array([config.roi.half_x_m, config.roi.half_y_m])
    centre = (u_centre * 2.0 - 1.0) * half * 0.9
    heading = u_heading * 2.0 * np.pi
    low, high = config.fp_length_m
    length = low + (high - low) * u_length
    t = np.linspace(-0.5, 0.5, n_points) * length[..., None]  # (F, K, n)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    normal = np.stack([-direction[..., 1], direction[..., 0]], axis=-1)
    bend = 0.02 * z_bend[..., None] * t ** 2
    points = (centre[..., None, :] + t[..., None] * direction[..., None, :] + bend[..., None] * normal[..., None, :]
              + config.point_sigma_m * z_points)
    points = np.clip(points, -half, half)
    classes = np.where(u_class < 0.5, int(MapClass.DIVIDER), int(MapClass.BOUNDARY)).astype(np.int8)
    scores = np.clip(config.fp_score + config.score_sigma * z_score, 0.01, 1.0)
    frame_of, slot_of = np.nonzero(used)
    n_fp = len(frame_of)
    return {"frame": frame_numbers[frame_of], "class": classes[frame_of, slot_of], "score": scores[frame_of, slot_of],
            "points": points[frame_of, slot_of], "track": list(range(first_id, first_id + n_fp))}


@dataclass(frozen=True)
class SimulatePredictor:
    """The `predict` stage's `Predictor` simulating perception from the scene's GT."""

    config: SimulateConfig = field(default_factory=SimulateConfig)
    name: str = field(default="simulate", init=False)
    needs_gt: bool = field(default=True, init=False)

    def predict_scene(self, scene: SceneInputs) -> ScenePredictions:
        if scene.gt_instances is None:
            raise PredictorError(f"simulate needs the scene's gt_instances (scene {scene_of(scene.frames)[1]})")
        return ScenePredictions(simulate_scene(scene.frames, scene.gt_instances, self.config))
