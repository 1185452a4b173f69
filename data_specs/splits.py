"""Split lists shipped with the package (copied from StreamMapNet's newsplit and MapTR's AV2 list)."""

from __future__ import annotations

import csv
import json
from functools import lru_cache
from importlib import resources

NUSCENES_SKIPPED_SCENES = frozenset({"scene-0499", "scene-0502", "scene-0515", "scene-0517"})


def _text(name: str) -> str:
    return resources.files("data_specs").joinpath("splits", name).read_text()


@lru_cache(maxsize=None)
def nuscenes_newsplit() -> dict[str, tuple[str, ...]]:
    """{'train': (...698 scene names), 'val': (...148)}."""
    data = json.loads(_text("nuscenes_newsplit_scenes.json"))
    return {name: tuple(scenes) for name, scenes in data.items()}


@lru_cache(maxsize=None)
def av2_newsplit(split: str) -> tuple[str, ...]:
    """AV2 log ids of the newsplit `train` (749) or `val` (149)."""
    if split not in ("train", "val"):
        raise ValueError(f"unknown AV2 newsplit {split!r} (known: train, val)")
    return tuple(line.strip() for line in _text(f"av2_newsplit_{split}_logs.txt").splitlines() if line.strip())


@lru_cache(maxsize=None)
def av2_oldsplit_val_frames() -> dict[str, tuple[int, ...]]:
    """MapTR's AV2 val keyframes: log_id -> sorted LiDAR timestamps (ns)."""
    frames: dict[str, list[int]] = {}
    for row in csv.DictReader(_text("av2_oldsplit_val_frames.csv").splitlines()):
        frames.setdefault(row["log_id"], []).append(int(row["timestamp_ns"]))
    return {log: tuple(sorted(ts)) for log, ts in frames.items()}
