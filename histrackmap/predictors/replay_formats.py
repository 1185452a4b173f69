"""Reading other tools' prediction files: which format a file is, and one frame's vectors from it.

Formats (each module cites the tool's code that fixes its layout, frame, normalisation, classes and
tokens):
- `submission_vector`: MapTracker / StreamMapNet `submission_vector.json` (`replay_maptracker`);
- `pos_predictions`: MapTracker's `pos_predictions.pkl`, its tracked rows with their `global_ids`
  (`replay_maptracker`; a pickle, read only with `trust_pickle=True`);
- `maptr`: MapTR / MapTRv2 `nuscmap_results.json` and `av2map_results.json`, 2-D or 3-D points
  (`replay_maptr`).

A file is parsed once per process (a one-entry cache keyed by path, size and mtime); each scene's
entries are checked when read, so errors name the file, the sample token, the scene and the field.
"""

from __future__ import annotations

import functools
import json
import pickle
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from histrackmap.predictors.replay_fields import FrameVectors, ReplayError
from histrackmap.predictors.replay_maptr import MAPTR, read_maptr
from histrackmap.predictors.replay_maptracker import (
    POS_PREDICTIONS,
    SUBMISSION_VECTOR,
    index_pos_predictions,
    read_pos_predictions,
    read_submission_vector,
)

PICKLE_SUFFIXES = (".pkl", ".pickle")
FORMATS = (SUBMISSION_VECTOR, POS_PREDICTIONS, MAPTR)

__all__ = ["FORMATS", "MAPTR", "POS_PREDICTIONS", "SUBMISSION_VECTOR", "ParsedFile", "ReplayError", "parse_file",
           "read_frame"]


@dataclass(frozen=True)
class ParsedFile:
    path: Path
    format: str  # one of FORMATS
    entries: Mapping[str, Any]  # sample key -> the file's raw per-frame entry


def parse_file(path: Path, *, trust_pickle: bool = False) -> ParsedFile:
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such prediction file")
    stat = path.stat()
    return _parse_cached(str(path.resolve()), stat.st_size, stat.st_mtime_ns, trust_pickle)


def read_frame(parsed: ParsedFile, key: str, scene_id: str, dataset: str) -> FrameVectors:
    """The checked, converted vectors of one frame's entry (`key` is in `parsed.entries`)."""
    where = f"{parsed.path}: sample {key} (scene {scene_id})"
    entry = parsed.entries[key]
    if parsed.format == MAPTR:
        return read_maptr(entry, where, lidar_frame=(dataset == "nuscenes"))
    if parsed.format == POS_PREDICTIONS:
        return read_pos_predictions(entry, where)
    return read_submission_vector(entry, where)


@functools.lru_cache(maxsize=1)
def _parse_cached(path_text: str, size: int, mtime_ns: int, trust_pickle: bool) -> ParsedFile:
    del size, mtime_ns  # part of the cache key only
    path = Path(path_text)
    if path.suffix.lower() in PICKLE_SUFFIXES:
        return _index(path, _unpickle(path, trust_pickle))
    try:
        with open(path, encoding="utf-8") as handle:
            document = json.load(handle)
    except json.JSONDecodeError as error:
        raise ReplayError(f"{path}: malformed JSON at line {error.lineno} column {error.colno}: {error.msg}") from None
    except UnicodeDecodeError as error:
        raise ReplayError(f"{path}: not a UTF-8 JSON file ({error.reason})") from None
    return _index(path, document)


def _unpickle(path: Path, trust_pickle: bool) -> Any:
    if not trust_pickle:
        raise ReplayError(f"{path}: refusing to unpickle a prediction file (a pickle can run arbitrary code); "
                          "convert it to JSON or pass trust_pickle=True (--trust-pickle) if you trust its source")
    try:
        with open(path, "rb") as handle:
            return pickle.load(handle)  # noqa: S301 - explicitly trusted by the caller
    except (pickle.UnpicklingError, EOFError) as error:
        raise ReplayError(f"{path}: not a readable pickle ({error})") from None
    except (ImportError, AttributeError) as error:  # a class of a module we do not have
        raise ReplayError(f"{path}: the pickle needs code this environment does not have ({error})") from None


def _index(path: Path, document: Any) -> ParsedFile:
    if isinstance(document, list) and all(isinstance(item, Mapping) and "global_ids" in item for item in document):
        return ParsedFile(path, POS_PREDICTIONS, index_pos_predictions(path, document))
    if not isinstance(document, Mapping) or "results" not in document:
        raise ReplayError(f"{path}: expected an object with a 'results' field (MapTracker / StreamMapNet "
                          "submission_vector.json, MapTR nuscmap_results.json / av2map_results.json) or MapTracker's "
                          "pos_predictions.pkl (a list of frames with global_ids)")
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
