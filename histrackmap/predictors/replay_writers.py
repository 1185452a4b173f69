"""Writing a `predictions` table the way other tools write their files (so their evaluators can read
ours, and so tests can replay ground truth exactly as each tool would have written it).

- `write_submission_json`: MapTracker / StreamMapNet `submission_vector.json` (keys: nuScenes sample
  tokens, AV2 `str(lidar timestamp)`), with our `track_ids` added unless `with_track_ids=False`.
- `write_pos_predictions`: MapTracker's `pos_predictions.pkl` (the rows with a track id, their ids
  as `global_ids`, 20 points per row flattened to 40 numbers when every row of a frame has 20).
- `write_maptr_json`: MapTR / MapTRv2 `nuscmap_results.json` / `av2map_results.json` (nuScenes
  points in MapTR's LiDAR frame, `type` in MapTR's class order, optional z column for MapTRv2's
  AV2 3-D output).

With `roi`, the points go through the tool's float32 normalisation first, as a network's output
does: MapTracker's `(p - origin) / (roi + 1e-5)` (its GT normalisation), denormalised with
`+ 1e-5` for the JSON and without it for the pickle (`replay_maptracker` cites the lines). Every
file is written atomically (temporary file, then rename).
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from data_specs import predictions as predictions_spec
from data_specs.common import points_to_list
from histrackmap.fileio import atomic_write_bytes, atomic_write_json
from histrackmap.predictors.replay_maptr import MAPTR_CLASS_NAMES, local_to_maptr
from histrackmap.types import MapClass, Roi

MAPTRACKER_EPS = 1e-5  # MapTracker's `roi_size + eps` (base_dataset.py L243)

__all__ = ["write_maptr_json", "write_pos_predictions", "write_submission_json"]


def write_submission_json(predictions: pa.Table, frames: pa.Table, path: Path, *, roi: Roi | None = None,
                          with_track_ids: bool = True) -> Path:
    """A MapTracker-style `submission_vector.json`; one entry per frame (empty lists where none)."""
    results: dict[str, dict[str, list[Any]]] = {}
    for frame in _frames(predictions, frames):
        entry: dict[str, list[Any]] = {"vectors": [], "scores": [], "labels": [], "props": []}
        if with_track_ids:
            entry["track_ids"] = []
        for points, class_id, score, track in frame.rows:
            if roi is not None:
                points = _maptracker_points(points, roi, eps=MAPTRACKER_EPS)
            entry["vectors"].append(points.tolist())
            entry["scores"].append(score)
            entry["labels"].append(class_id)
            entry["props"].append(False)
            if with_track_ids:
                entry["track_ids"].append(track)
        results[frame.maptracker_key] = entry
    document = {"meta": {"output_format": "vector", "use_camera": True, "use_lidar": False, "use_radar": False,
                         "use_map": False, "use_external": False, "histrackmap": _provenance(frames)},
                "results": results}
    return atomic_write_json(Path(path), document, separators=(",", ":"))


def write_pos_predictions(predictions: pa.Table, frames: pa.Table, path: Path, *, roi: Roi | None = None) -> Path:
    """MapTracker's `pos_predictions.pkl`: per frame, the rows with a track id (`global_ids`)."""
    document = []
    for frame in _frames(predictions, frames):
        rows = [row for row in frame.rows if row[3] is not None]
        flat = [(_maptracker_points(p, roi, eps=0.0) if roi is not None else p).reshape(-1) for p, _, _, _ in rows]
        vectors: np.ndarray | list[np.ndarray] = flat  # vectors of unequal lengths stay a list
        if not flat:
            vectors = np.zeros((0, 40), dtype=np.float32)
        elif len({len(v) for v in flat}) == 1:
            vectors = np.stack(flat)  # (N, 2 * points), as MapTracker's head writes them
        document.append({
            "vectors": vectors,
            "labels": np.asarray([r[1] for r in rows], dtype=np.int64),
            "scores": np.asarray([r[2] for r in rows], dtype=np.float32),
            "global_ids": np.asarray([r[3] for r in rows], dtype=np.int64),
            "scene_name": frame.scene_id, "local_idx": frame.local_idx,
            "meta": {"token": frame.maptracker_key},
        })
    return atomic_write_bytes(Path(path), pickle.dumps(document, protocol=pickle.HIGHEST_PROTOCOL))


def write_maptr_json(predictions: pa.Table, frames: pa.Table, path: Path, *, z_m: float | None = None) -> Path:
    """MapTR's result JSON; `z_m`: add a z column of that height (MapTRv2's AV2 3-D output)."""
    results = []
    for frame in _frames(predictions, frames):
        vectors = []
        for points, class_id, score, _ in frame.rows:
            if frame.dataset == "nuscenes":
                points = local_to_maptr(points)
            if z_m is not None:
                points = np.column_stack([points, np.full(len(points), z_m)])
            name = MapClass(class_id).label
            vectors.append({"pts": points.tolist(), "pts_num": len(points), "cls_name": name,
                            "type": MAPTR_CLASS_NAMES.index(name), "confidence_level": score})
        results.append({"sample_token": frame.sample_token, "vectors": vectors})
    return atomic_write_json(Path(path), {"meta": {"use_camera": True, "use_lidar": False, "use_radar": False,
                                                   "use_map": False, "use_external": True,
                                                   "histrackmap": _provenance(frames)},
                                          "results": results}, separators=(",", ":"))


class _Frame:
    """One frame of `frames` and its prediction rows `(points, class_id, score, track_id)`."""

    def __init__(self, dataset: str, scene_id: str, local_idx: int, sample_token: str, timestamp_ns: int) -> None:
        self.dataset, self.scene_id, self.local_idx = dataset, scene_id, local_idx
        self.sample_token, self.timestamp_ns = sample_token, timestamp_ns
        self.rows: list[tuple[NDArray[np.float64], int, float, int | None]] = []

    @property
    def maptracker_key(self) -> str:
        """MapTracker's token: the sample token (nuScenes), `str(lidar timestamp)` (AV2)."""
        return str(self.timestamp_ns) if self.dataset == "av2" else self.sample_token


def _frames(predictions: pa.Table, frames: pa.Table) -> Iterator[_Frame]:
    """Every frame in (scene, frame_index) order with its rows in table order; refuses rows without a frame."""
    predictions = predictions_spec.validate(predictions)
    frames = frames.sort_by([("scene_id", "ascending"), ("frame_index", "ascending")])
    by_key: dict[tuple[str, int], _Frame] = {}
    for dataset, scene, index, token, timestamp in zip(*(frames.column(c).to_pylist() for c in (
            "dataset", "scene_id", "frame_index", "sample_token", "timestamp_ns"))):
        by_key[(scene, int(index))] = _Frame(dataset, scene, int(index), str(token), int(timestamp))
    tokens = [f.sample_token for f in by_key.values()]
    if len(set(tokens)) != len(tokens):
        raise ValueError("frames.sample_token is not unique")
    points = points_to_list(predictions.column("points"))
    for row, (scene, frame, class_id, score, track) in enumerate(zip(*(predictions.column(c).to_pylist() for c in (
            "scene_id", "frame_index", "class_id", "score", "track_id")))):
        target = by_key.get((scene, int(frame)))
        if target is None:
            raise ValueError(f"predictions row {row} (scene {scene}, frame {frame}) has no frame in the frames table")
        target.rows.append((np.asarray(points[row], dtype=np.float64), int(class_id), score, track))
    yield from by_key.values()


def _maptracker_points(points: NDArray[np.float64], roi: Roi, *, eps: float) -> NDArray[np.float64]:
    """MapTracker's float32 round trip: normalised by `roi + 1e-5`, denormalised by `roi + eps`."""
    size = np.array([roi.x_extent_m, roi.y_extent_m])
    origin = -size / 2
    normalised = ((points - origin) / (size + MAPTRACKER_EPS)).astype(np.float32)  # what the network outputs
    return normalised.astype(np.float64) * (size + eps) + origin


def _provenance(frames: pa.Table) -> dict[str, Any]:
    return {"writer": "histrackmap.predictors.replay_writers",
            "datasets": sorted(set(frames.column("dataset").to_pylist())),
            "scene_ids": sorted(set(frames.column("scene_id").to_pylist()))}
