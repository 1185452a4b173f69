"""Checked fields of replayed prediction files: points, classes, scores, track ids.

Every reader of `replay_formats` turns one frame's entry into `FrameVectors` with these helpers, so
that every error names the file, the sample, the scene and the field (`where`).

Classes: our ids are MapTracker's `cat2id` (ped_crossing 0, divider 1, boundary 2). Classes other
tools predict and we do not score (`EXTRA_CLASS_NAMES`: MapTRv2's `centerline`) are skipped and
counted per name, never an error; an unknown name or id is an error (a typo must not vanish).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from histrackmap.predictors.base import PredictorError
from histrackmap.types import CLASS_IDS, MapClass

EXTRA_CLASS_NAMES = ("centerline",)
"""Classes of other tools that we do not score: their vectors are skipped and counted."""


class ReplayError(PredictorError):
    """A prediction file is unreadable or malformed; the message names file, sample/scene and field."""


@dataclass(frozen=True)
class Vector:
    """One predicted element, converted to our classes and local frame (metres)."""

    points_xy: NDArray[np.float64]
    class_id: int
    score: float
    track_id: int | None


@dataclass(frozen=True)
class FrameVectors:
    """One frame's vectors, and how many were skipped per extra class name."""

    vectors: tuple[Vector, ...] = ()
    skipped: Mapping[str, int] = field(default_factory=dict)


def frame_vectors(items: list[tuple[NDArray[np.float64], int | str, float, int | None]]) -> FrameVectors:
    """`(points, class id or skipped class name, score, track id)` per vector -> FrameVectors."""
    skipped: dict[str, int] = {}
    kept = []
    for points, class_id, score, track in items:
        if isinstance(class_id, str):
            skipped[class_id] = skipped.get(class_id, 0) + 1
        else:
            kept.append(Vector(points, class_id, score, track))
    return FrameVectors(tuple(kept), skipped)


def list_field(entry: Mapping[str, Any], name: str, where: str) -> list[Any]:
    if name not in entry:
        raise ReplayError(f"{where}: {name}: missing")
    value = entry[name]
    if isinstance(value, np.ndarray):
        return list(value)
    if not isinstance(value, list | tuple):
        raise ReplayError(f"{where}: {name}: expected a list, got {type(value).__name__}")
    return list(value)


def points_xy(value: Any, field_name: str) -> NDArray[np.float64]:
    """`[[x, y], ...]` or `[[x, y, z], ...]` (z dropped) or a flat `[x0, y0, x1, y1, ...]`, in metres."""
    try:
        points = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ReplayError(f"{field_name}: expected a list of [x, y] numbers") from None
    if points.ndim == 1 and points.size % 2 == 0:
        points = points.reshape(-1, 2)  # flat [x0, y0, x1, y1, ...] (MapTracker's (N, 40) pos vectors)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ReplayError(f"{field_name}: expected a list of [x, y] or [x, y, z] points, got shape {points.shape}")
    if len(points) < 2:
        raise ReplayError(f"{field_name}: a polyline needs at least 2 points, got {len(points)}")
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise ReplayError(f"{field_name}[{bad}]: non-finite coordinate {points[bad].tolist()}")
    return np.ascontiguousarray(points[:, :2])


def class_of(value: Any, field_name: str, *, names: tuple[str, ...] | None) -> int | str:
    """Our class id, or the name of an extra class to skip.

    `names`: the tool's class names in the order of its ids (MapTR's `type`); None: ids are ours
    (MapTracker's cat2id). Names are accepted in any case.
    """
    if isinstance(value, str):
        if value.lower() in EXTRA_CLASS_NAMES:
            return value.lower()
        try:
            return int(MapClass.from_label(value))
        except ValueError as error:
            raise ReplayError(f"{field_name}: {error}; skipped without error: {', '.join(EXTRA_CLASS_NAMES)}") from None
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ReplayError(f"{field_name}: expected a class id or name, got {value!r}")
    if names is not None:
        if not 0 <= int(value) < len(names):
            raise ReplayError(f"{field_name}: unknown class id {value} (known: {dict(enumerate(names))})")
        return class_of(names[int(value)], field_name, names=None)
    if int(value) not in CLASS_IDS:
        raise ReplayError(f"{field_name}: unknown class id {value} (0 ped_crossing, 1 divider, 2 boundary)")
    return int(value)


def score_of(value: Any, field_name: str) -> float:
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ReplayError(f"{field_name}: expected a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise ReplayError(f"{field_name}: non-finite score {value}")
    return float(value)


def track_id_of(value: Any, field_name: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ReplayError(f"{field_name}: expected an integer track id or null, got {value!r}")
    return int(value)
