"""The `replay` predictor: a scene's predictions read from a file another model wrote.

Sources: MapTracker / StreamMapNet `submission_vector.json`, MapTR `nuscmap_results.json` (see
`replay_formats` for both layouts and the frame / class conversions) and our own `predictions`
Parquet. JSON (and Parquet) only by default; pickles only with `trust_pickle=True`.

A frame of the scene that the file does not list gets no predictions; `replay_scene` returns how
many (and logs a warning). Where the file gives no track ids, `ReplayPredictor` runs the
history-map tracker. `write_submission_json` writes a MapTracker-style file (plus our `track_ids`)
that replays to the same table.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from data_specs import predictions as predictions_spec
from data_specs.common import ContractError, points_to_list
from histrackmap.fileio import atomic_write_json
from histrackmap.predictors.base import check_scene_predictions, scene_of
from histrackmap.predictors.replay_formats import ReplayError, Vector, parse_file, read_vectors
from histrackmap.predictors.tables import predictions_table
from histrackmap.tracking import TrackerConfig, track_scene

log = logging.getLogger(__name__)

PARQUET_SUFFIXES = (".parquet", ".pq")

__all__ = ["ReplayError", "ReplayPredictor", "ReplayResult", "load_predictions", "replay_scene",
           "write_submission_json"]


@dataclass(frozen=True)
class ReplayResult:
    """A scene's replayed predictions and what was missing from the file."""

    predictions: pa.Table
    source_format: str  # "submission_vector", "maptr" or "parquet"
    n_frames: int
    missing_tokens: tuple[str, ...]  # sample tokens of the scene's frames absent from the file

    @property
    def n_missing_frames(self) -> int:
        return len(self.missing_tokens)


def load_predictions(path: Path, frames: pa.Table, *, trust_pickle: bool = False) -> pa.Table:
    """The predictions of the scene in `frames` from a prediction file (see `replay_scene`)."""
    return replay_scene(path, frames, trust_pickle=trust_pickle).predictions


def replay_scene(path: Path, frames: pa.Table, *, trust_pickle: bool = False) -> ReplayResult:
    """Read the scene's predictions; frames absent from the file get none and are counted."""
    path = Path(path)
    dataset, scene_id = scene_of(frames)
    frames = frames.sort_by("frame_index")
    if path.suffix.lower() in PARQUET_SUFFIXES:
        return _replay_parquet(path, frames, dataset, scene_id)
    parsed = parse_file(path, trust_pickle=trust_pickle)
    rows: dict[str, list[Any]] = {"frame": [], "class": [], "score": [], "track": [], "points": []}
    missing = []
    for frame_index, token, keys in _frame_keys(frames, scene_id):
        key = next((k for k in keys if k in parsed.entries), None)
        if key is None:
            missing.append(token)
            continue
        vectors: list[Vector] = read_vectors(parsed, key, scene_id, dataset)
        rows["frame"].extend([frame_index] * len(vectors))
        rows["class"].extend(v.class_id for v in vectors)
        rows["score"].extend(v.score for v in vectors)
        rows["track"].extend(v.track_id for v in vectors)
        rows["points"].extend(v.points_xy for v in vectors)
    table = predictions_table(dataset, scene_id, rows["frame"], rows["class"], rows["score"], rows["points"],
                              rows["track"])
    _report_missing(path, scene_id, len(frames), missing)
    return ReplayResult(table, parsed.format, len(frames), tuple(missing))


def _frame_keys(frames: pa.Table, scene_id: str) -> Iterator[tuple[int, str, tuple[str, ...]]]:
    """Per frame: its index, its token and the keys a file may use for it.

    nuScenes files key by sample token; MapTracker's AV2 files by the LiDAR timestamp, MapTR's by
    `<log_id>_<timestamp>`.
    """
    for frame_index, token, timestamp in zip(frames.column("frame_index").to_pylist(),
                                             frames.column("sample_token").to_pylist(),
                                             frames.column("timestamp_ns").to_pylist()):
        keys = tuple(k for k in (token, str(timestamp), f"{scene_id}_{timestamp}") if k)
        yield int(frame_index), str(token), keys


def _report_missing(path: Path, scene_id: str, n_frames: int, missing: list[str]) -> None:
    if not missing:
        return
    if len(missing) == n_frames:
        log.warning("%s: none of the %d frames of scene %s is in the file; the scene has no predictions",
                    path, n_frames, scene_id)
    else:
        log.warning("%s: %d of the %d frames of scene %s are not in the file (first: %s); they have no predictions",
                    path, len(missing), n_frames, scene_id, missing[0])


def _replay_parquet(path: Path, frames: pa.Table, dataset: str, scene_id: str) -> ReplayResult:
    try:
        table = predictions_spec.validate(path)
    except ContractError as error:
        raise ReplayError(str(error)) from None
    table = table.filter(pc.equal(table.column("scene_id"), scene_id))
    try:
        table = check_scene_predictions(table, frames, source=str(path))
    except ValueError as error:
        raise ReplayError(str(error)) from None
    if len(table) and set(pc.unique(table.column("dataset")).to_pylist()) != {dataset}:
        raise ReplayError(f"{path}: scene {scene_id}: predictions.dataset differs from the frames' {dataset!r}")
    return ReplayResult(table.sort_by([("frame_index", "ascending")]) if not _sorted(table) else table,
                        "parquet", len(frames), ())


def _sorted(table: pa.Table) -> bool:
    frame = table.column("frame_index").to_numpy()
    return bool(np.all(np.diff(frame) >= 0))


def write_submission_json(predictions: pa.Table, frames: pa.Table, path: Path) -> Path:
    """Write a MapTracker-style `submission_vector.json` (atomically), with our `track_ids` added.

    One entry per frame in `frames` (empty lists for frames without predictions), keyed by sample
    token; labels are class ids (MapTracker's cat2id); points in the local frame, metres.
    """
    path = Path(path)
    predictions = predictions_spec.validate(predictions)
    token_of = {(s, int(f)): t for s, f, t in zip(frames.column("scene_id").to_pylist(),
                                                   frames.column("frame_index").to_pylist(),
                                                   frames.column("sample_token").to_pylist())}
    if len(set(token_of.values())) != len(token_of):
        raise ValueError("write_submission_json: frames.sample_token is not unique")
    results: dict[str, dict[str, list[Any]]] = {
        t: {"vectors": [], "scores": [], "labels": [], "track_ids": []} for t in token_of.values()}
    points = points_to_list(predictions.column("points"))
    for row, (scene, frame, class_id, score, track) in enumerate(zip(
            predictions.column("scene_id").to_pylist(), predictions.column("frame_index").to_pylist(),
            predictions.column("class_id").to_pylist(), predictions.column("score").to_pylist(),
            predictions.column("track_id").to_pylist())):
        token = token_of.get((scene, int(frame)))
        if token is None:
            raise ValueError(f"write_submission_json: predictions row {row} (scene {scene}, frame {frame}) "
                             "has no frame in the frames table")
        entry = results[token]
        entry["vectors"].append(points[row].tolist())
        entry["scores"].append(score)
        entry["labels"].append(int(class_id))
        entry["track_ids"].append(track)
    datasets = sorted(set(frames.column("dataset").to_pylist()))
    document = {
        "meta": {"output_format": "vector", "use_camera": True, "use_lidar": False, "use_radar": False,
                 "use_map": False, "use_external": False,
                 "histrackmap": {"writer": "histrackmap.predictors.replay", "datasets": datasets,
                                 "scene_ids": sorted(set(frames.column("scene_id").to_pylist()))}},
        "results": results,
    }
    atomic_write_json(path, document, separators=(",", ":"))
    return path


@dataclass(frozen=True)
class ReplayPredictor:
    """`predict` stage predictor replaying a file; the tracker assigns ids where the file has none.

    `tracker=None` leaves missing track ids null.
    """

    path: Path
    trust_pickle: bool = False
    tracker: TrackerConfig | None = field(default_factory=TrackerConfig)
    name: str = field(default="replay", init=False)
    needs_gt: bool = field(default=False, init=False)

    def config_dict(self) -> dict[str, Any]:
        return {"predictor": self.name, "path": str(self.path), "trust_pickle": self.trust_pickle,
                "tracker": None if self.tracker is None else self.tracker.to_dict()}

    def predict_scene(self, frames: pa.Table, gt_instances: pa.Table | None = None) -> pa.Table:
        del gt_instances  # replay reads its file only
        table = replay_scene(self.path, frames, trust_pickle=self.trust_pickle).predictions
        if self.tracker is not None and table.column("track_id").null_count:
            table = track_scene(frames, table, self.tracker)
        return table
