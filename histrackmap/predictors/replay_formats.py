"""Reading other models' prediction files: MapTracker / StreamMapNet and MapTR layouts.

- **MapTracker / StreamMapNet `submission_vector.json`** (their `format_results`):
  `{"meta": {..., "output_format": "vector"}, "results": {token: {"vectors": [[[x, y], ...], ...],
  "scores": [...], "labels": [...], ...}}}`. Vectors are metres in the ego / local frame we use
  (x forward, y left; MapTracker's convention is ours). `labels` are MapTracker's `cat2id` ids,
  which are ours (ped_crossing 0, divider 1, boundary 2); class names are accepted too. Our
  writer adds `"track_ids"` (int or null per vector); MapTracker's own files have none.
  Tokens: nuScenes sample tokens; AV2 keys are the LiDAR timestamp (`str(ts)`).
- **MapTR `nuscmap_results.json`** (MapTR's `_format_bbox`): `{"meta": ..., "results": [{"sample_token":
  token, "vectors": [{"pts": [[x, y], ...], "pts_num": n, "cls_name": name, "type": id,
  "confidence_level": score}, ...]}, ...]}` (a dict keyed by token is accepted too). MapTR's `type`
  ids differ from ours: divider 0, ped_crossing 1, boundary 2 (`MAPTR_CLASS_NAMES`); `cls_name` wins
  when present. nuScenes points are in MapTR's LiDAR-aligned patch frame (x in [-15, 15] to the
  right, y in [-30, 30] forward): ours is the same patch turned by -90 deg, `(x, y) -> (y, -x)`.
  AV2 results (`av2map_results.json`, keys `<log_id>_<timestamp>`) are already x-forward.

Files are parsed once per process (a one-entry cache keyed by path, size and mtime), and each
scene's entries are checked when read, so errors name the file, the sample token, the scene and
the field.
"""

from __future__ import annotations

import functools
import json
import math
import pickle
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from histrackmap.predictors.base import PredictorError
from histrackmap.types import MapClass

SUBMISSION_VECTOR = "submission_vector"
MAPTR = "maptr"
MAPTR_CLASS_NAMES = ("divider", "ped_crossing", "boundary")
"""MapTR's class order (its `type` ids)."""
PICKLE_SUFFIXES = (".pkl", ".pickle")


class ReplayError(PredictorError):
    """A prediction file is unreadable or malformed; the message names file, sample/scene and field."""


@dataclass(frozen=True)
class Vector:
    """One predicted element, converted to our classes and local frame."""

    points_xy: NDArray[np.float64]
    class_id: int
    score: float
    track_id: int | None


@dataclass(frozen=True)
class ParsedFile:
    path: Path
    format: str
    entries: Mapping[str, Any]  # sample key -> the file's raw per-frame entry


def parse_file(path: Path, *, trust_pickle: bool = False) -> ParsedFile:
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such prediction file")
    stat = path.stat()
    return _parse_cached(str(path.resolve()), stat.st_size, stat.st_mtime_ns, trust_pickle)


@functools.lru_cache(maxsize=1)
def _parse_cached(path_text: str, size: int, mtime_ns: int, trust_pickle: bool) -> ParsedFile:
    del size, mtime_ns  # part of the cache key only
    path = Path(path_text)
    if path.suffix.lower() in PICKLE_SUFFIXES:
        if not trust_pickle:
            raise ReplayError(f"{path}: refusing to unpickle a prediction file (a pickle can run arbitrary code); "
                              "convert it to JSON or pass trust_pickle=True (--trust-pickle) if you trust its source")
        with open(path, "rb") as handle:
            document = pickle.load(handle)  # noqa: S301 - explicitly trusted by the caller
    else:
        try:
            with open(path, encoding="utf-8") as handle:
                document = json.load(handle)
        except json.JSONDecodeError as error:
            raise ReplayError(f"{path}: malformed JSON at line {error.lineno} column {error.colno}: {error.msg}") from None
        except UnicodeDecodeError as error:
            raise ReplayError(f"{path}: not a UTF-8 JSON file ({error.reason})") from None
    return _index(path, document)


def _index(path: Path, document: Any) -> ParsedFile:
    if not isinstance(document, Mapping) or "results" not in document:
        raise ReplayError(f"{path}: expected an object with a 'results' field (MapTracker / StreamMapNet "
                          "submission_vector.json or MapTR nuscmap_results.json)")
    results = document["results"]
    if isinstance(results, list):
        entries: dict[str, Any] = {}
        for position, item in enumerate(results):
            if not isinstance(item, Mapping) or "sample_token" not in item:
                raise ReplayError(f"{path}: results[{position}]: expected an object with 'sample_token' and 'vectors'")
            entries[str(item["sample_token"])] = item
        return ParsedFile(path, MAPTR, entries)
    if not isinstance(results, Mapping):
        raise ReplayError(f"{path}: 'results' must be an object keyed by sample token or a list, got {type(results).__name__}")
    entries = {str(key): value for key, value in results.items()}
    return ParsedFile(path, _detect(path, entries), entries)


def _detect(path: Path, entries: Mapping[str, Any]) -> str:
    for token, entry in entries.items():
        if isinstance(entry, list):
            return MAPTR
        if not isinstance(entry, Mapping):
            raise ReplayError(f"{path}: sample {token}: expected an object, got {type(entry).__name__}")
        if "labels" in entry or "scores" in entry:
            return SUBMISSION_VECTOR
        vectors = entry.get("vectors")
        if isinstance(vectors, list) and vectors:
            return MAPTR if isinstance(vectors[0], Mapping) else SUBMISSION_VECTOR
    return SUBMISSION_VECTOR


def read_vectors(parsed: ParsedFile, key: str, scene_id: str, dataset: str) -> list[Vector]:
    """The checked, converted vectors of one frame's entry."""
    where = f"{parsed.path}: sample {key} (scene {scene_id})"
    entry = parsed.entries[key]
    if parsed.format == MAPTR:
        return _read_maptr(entry, where, rotate_lidar=(dataset == "nuscenes"))
    return _read_submission_vector(entry, where)


def _read_submission_vector(entry: Any, where: str) -> list[Vector]:
    if not isinstance(entry, Mapping):
        raise ReplayError(f"{where}: expected an object with vectors / scores / labels")
    vectors = _list_field(entry, "vectors", where)
    scores = _list_field(entry, "scores", where)
    labels = _list_field(entry, "labels", where)
    track_ids = entry.get("track_ids")
    if track_ids is not None and not isinstance(track_ids, list | tuple | np.ndarray):
        raise ReplayError(f"{where}: track_ids: expected a list, got {type(track_ids).__name__}")
    lengths = {"vectors": len(vectors), "scores": len(scores), "labels": len(labels)}
    if track_ids is not None:
        lengths["track_ids"] = len(track_ids)
    if len(set(lengths.values())) > 1:
        raise ReplayError(f"{where}: fields differ in length ({', '.join(f'{k} {v}' for k, v in lengths.items())})")
    return [
        Vector(_points(vectors[i], f"{where}: vectors[{i}]"), _class_id(labels[i], f"{where}: labels[{i}]", names=None),
               _score(scores[i], f"{where}: scores[{i}]"),
               None if track_ids is None else _track_id(track_ids[i], f"{where}: track_ids[{i}]"))
        for i in range(len(vectors))
    ]


def _read_maptr(entry: Any, where: str, *, rotate_lidar: bool) -> list[Vector]:
    if isinstance(entry, list):
        vectors = entry
    elif isinstance(entry, Mapping):
        vectors = _list_field(entry, "vectors", where)
    else:
        raise ReplayError(f"{where}: expected an object with 'vectors' or a list of vectors")
    out = []
    for i, vector in enumerate(vectors):
        field = f"{where}: vectors[{i}]"
        if not isinstance(vector, Mapping):
            raise ReplayError(f"{field}: expected an object with pts / cls_name / confidence_level")
        if "pts" not in vector:
            raise ReplayError(f"{field}.pts: missing")
        points = _points(vector["pts"], f"{field}.pts")
        if rotate_lidar:
            points = np.column_stack([points[:, 1], -points[:, 0]])
        if "cls_name" in vector:
            class_id = _class_id(vector["cls_name"], f"{field}.cls_name", names=None)
        elif "type" in vector:
            class_id = _class_id(vector["type"], f"{field}.type", names=MAPTR_CLASS_NAMES)
        else:
            raise ReplayError(f"{field}: missing cls_name (or MapTR type id)")
        score_key = "confidence_level" if "confidence_level" in vector else "score"
        if score_key not in vector:
            raise ReplayError(f"{field}.confidence_level: missing")
        track = vector.get("track_id")
        out.append(Vector(points, class_id, _score(vector[score_key], f"{field}.{score_key}"),
                          None if track is None else _track_id(track, f"{field}.track_id")))
    return out


def _list_field(entry: Mapping[str, Any], name: str, where: str) -> list[Any]:
    if name not in entry:
        raise ReplayError(f"{where}: {name}: missing")
    value = entry[name]
    if isinstance(value, np.ndarray):
        return list(value)
    if not isinstance(value, list | tuple):
        raise ReplayError(f"{where}: {name}: expected a list, got {type(value).__name__}")
    return list(value)


def _points(value: Any, field: str) -> NDArray[np.float64]:
    try:
        points = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ReplayError(f"{field}: expected a list of [x, y] numbers") from None
    if points.ndim == 1 and points.size % 2 == 0:
        points = points.reshape(-1, 2)  # flat [x0, y0, x1, y1, ...]
    if points.ndim != 2 or points.shape[1] != 2:
        raise ReplayError(f"{field}: expected a list of [x, y] points, got shape {points.shape}")
    if len(points) < 2:
        raise ReplayError(f"{field}: a polyline needs at least 2 points, got {len(points)}")
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise ReplayError(f"{field}[{bad}]: non-finite coordinate {points[bad].tolist()}")
    return points


def _class_id(value: Any, field: str, *, names: tuple[str, ...] | None) -> int:
    if isinstance(value, str):
        try:
            return int(MapClass.from_label(value))
        except ValueError as error:
            raise ReplayError(f"{field}: {error}") from None
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ReplayError(f"{field}: expected a class id or name, got {value!r}")
    if names is not None:
        if not 0 <= int(value) < len(names):
            raise ReplayError(f"{field}: unknown MapTR class id {value} (known: {dict(enumerate(names))})")
        return int(MapClass.from_label(names[int(value)]))
    if int(value) not in {int(c) for c in MapClass}:
        raise ReplayError(f"{field}: unknown class id {value} (0 ped_crossing, 1 divider, 2 boundary)")
    return int(value)


def _score(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ReplayError(f"{field}: expected a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise ReplayError(f"{field}: non-finite score {value}")
    return float(value)


def _track_id(value: Any, field: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ReplayError(f"{field}: expected an integer track id or null, got {value!r}")
    return int(value)
