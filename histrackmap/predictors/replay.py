"""The `replay` predictor: a scene's predictions read from a file another model wrote.

Sources (`replay_formats`): MapTracker / StreamMapNet `submission_vector.json`, MapTracker's
`pos_predictions.pkl` (with `trust_pickle=True`), MapTR / MapTRv2 `nuscmap_results.json` and
`av2map_results.json`, and our own `predictions` Parquet. Every vector the file holds becomes a row
(no score threshold: mAP ranks them all, as each tool's evaluator does); the file's track ids are
kept where it has them. Vectors of classes we do not score (MapTRv2's centerlines) are skipped
and counted (`ReplayResult.skipped`).

Frames: a frame of the scene that the file does not list gets no predictions and is counted
(`ReplayResult.missing_tokens`, logged); a file that lists none of the scene's frames is an
error naming the file and the scene (a wrong file must not read as a bad model). A Parquet
file has no per-frame entries: one without a row of the scene is that error.

`ReplayPredictor` is replay behind the `predict` stage's one interface (`base.Predictor`). The
writers are in `replay_writers`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from data_specs import predictions as predictions_spec
from data_specs.common import ContractError
from histrackmap.predictors.base import SceneInputs, ScenePredictions, check_scene_predictions, scene_of
from histrackmap.predictors.replay_formats import ReplayError, parse_file, read_frame
from histrackmap.predictors.replay_writers import write_submission_json
from histrackmap.predictors.tables import predictions_table

log = logging.getLogger(__name__)

PARQUET_SUFFIXES = (".parquet", ".pq")
PARQUET = "parquet"

__all__ = ["ReplayError", "ReplayPredictor", "ReplayResult", "load_predictions", "replay_scene",
           "write_submission_json"]


@dataclass(frozen=True)
class ReplayResult:
    """A scene's replayed predictions, what was missing from the file and what was skipped."""

    predictions: pa.Table
    source_format: str  # "submission_vector", "pos_predictions", "maptr" or "parquet"
    n_frames: int
    missing_tokens: tuple[str, ...] = ()  # sample tokens of the scene's frames absent from the file
    skipped: Mapping[str, int] = field(default_factory=dict)  # vectors of classes we do not score, per name

    @property
    def n_frames_missing(self) -> int:
        return len(self.missing_tokens)

    @property
    def n_skipped(self) -> int:
        return int(sum(self.skipped.values()))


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
    missing: list[str] = []
    skipped: dict[str, int] = {}
    for frame_index, token, keys in _frame_keys(frames, scene_id):
        key = next((k for k in keys if k in parsed.entries), None)
        if key is None:
            missing.append(token)
            continue
        frame = read_frame(parsed, key, scene_id, dataset)
        for name, count in frame.skipped.items():
            skipped[name] = skipped.get(name, 0) + count
        rows["frame"].extend([frame_index] * len(frame.vectors))
        rows["class"].extend(v.class_id for v in frame.vectors)
        rows["score"].extend(v.score for v in frame.vectors)
        rows["track"].extend(v.track_id for v in frame.vectors)
        rows["points"].extend(v.points_xy for v in frame.vectors)
    _check_missing(path, parsed.format, scene_id, len(frames), missing)
    if skipped:
        log.info("%s: scene %s: skipped %s (classes we do not score)", path, scene_id,
                 ", ".join(f"{count} {name}" for name, count in sorted(skipped.items())))
    table = predictions_table(dataset, scene_id, rows["frame"], rows["class"], rows["score"], rows["points"],
                              rows["track"])
    return ReplayResult(table, parsed.format, len(frames), tuple(missing), dict(sorted(skipped.items())))


def _frame_keys(frames: pa.Table, scene_id: str) -> Iterator[tuple[int, str, tuple[str, ...]]]:
    """Per frame: its index, its token and the keys a file may use for it.

    nuScenes files key by sample token; MapTracker's AV2 files by the LiDAR timestamp, MapTR's by
    `<log_id>_<timestamp>` (the formats' modules cite where each tool sets its tokens).
    """
    for frame_index, token, timestamp in zip(frames.column("frame_index").to_pylist(),
                                             frames.column("sample_token").to_pylist(),
                                             frames.column("timestamp_ns").to_pylist()):
        keys = tuple(k for k in (token, str(timestamp), f"{scene_id}_{timestamp}") if k)
        yield int(frame_index), str(token), keys


def _check_missing(path: Path, source_format: str, scene_id: str, n_frames: int, missing: list[str]) -> None:
    if len(missing) == n_frames:
        raise ReplayError(f"{path}: none of the {n_frames} frames of scene {scene_id} is in this {source_format} file "
                          f"(first sample token: {missing[0]}): is it the file of this dataset and split?")
    if missing:
        log.warning("%s: %d of the %d frames of scene %s are not in the file (first: %s); they have no predictions",
                    path, len(missing), n_frames, scene_id, missing[0])


def _replay_parquet(path: Path, frames: pa.Table, dataset: str, scene_id: str) -> ReplayResult:
    try:
        table = predictions_spec.validate(path)
    except ContractError as error:
        raise ReplayError(str(error)) from None
    table = table.filter(pc.equal(table.column("scene_id"), scene_id))
    if len(table) == 0:
        raise ReplayError(f"{path}: no prediction of scene {scene_id} ({len(frames)} frames) in this Parquet file: "
                          "is it the file of this dataset and split?")
    try:
        table = check_scene_predictions(table, frames, source=str(path))
    except ValueError as error:
        raise ReplayError(str(error)) from None
    if set(pc.unique(table.column("dataset")).to_pylist()) != {dataset}:
        raise ReplayError(f"{path}: scene {scene_id}: predictions.dataset differs from the frames' {dataset!r}")
    if not bool(np.all(np.diff(table.column("frame_index").to_numpy()) >= 0)):
        table = table.sort_by([("frame_index", "ascending")])
    return ReplayResult(table, PARQUET, len(frames))


@dataclass(frozen=True)
class ReplayPredictor:
    """The `predict` stage's `Predictor` replaying a file (`trust_pickle`: allow a pickled one).

    Its notes say the file's format, how many of the scene's frames it lacks and how many vectors of
    classes we do not score it held (per class name): the report reads them from the manifest.
    """

    path: Path
    trust_pickle: bool = False
    name: str = field(default="replay", init=False)
    needs_gt: bool = field(default=False, init=False)

    def predict_scene(self, scene: SceneInputs) -> ScenePredictions:
        result = replay_scene(self.path, scene.frames, trust_pickle=self.trust_pickle)
        return ScenePredictions(result.predictions, {
            "source_format": result.source_format, "n_frames_missing": result.n_frames_missing,
            "n_pred_skipped": result.n_skipped, "pred_skipped": dict(result.skipped)})
