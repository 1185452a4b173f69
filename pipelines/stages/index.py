"""`index` stage: the scenes of a dataset split -> `scenes.parquet` (scene_id, location, n_frames, files).

The key must cover the dataset files that listing reads, which are only known after listing once.
So, like ccache's direct mode, a small pointer per (dataset, root, split, config) remembers which
files the last listing read; a run re-fingerprints those (content hash of small files, size and
mtime of large ones, entry names of the folders above them, so added or removed scenes count) and
looks the artifact up by the resulting key. Only when that misses is the dataset listed again.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from data_specs.common import read_table, write_table
from histrackmap.datasets import api
from histrackmap.fileio import atomic_write_json
from histrackmap.datasets.base import ExtractConfig, SceneInfo
from pipelines.cache import (
    ArtifactRef, ArtifactStore, action_key, canonical_json, fingerprint_files, sha256_text,
)
from pipelines.codedigest import stage_code_digest
from pipelines.stages.common import DatasetRef, SceneRecord
from pipelines.toolchain import stage_toolchain

NAME = "index"
VERSION = 1
SCENES_FILE = "scenes.parquet"

SCENES_SCHEMA = pa.schema([
    ("dataset", pa.string()),
    ("scene_id", pa.string()),
    ("location", pa.string()),
    ("n_frames", pa.int32()),
    ("files", pa.list_(pa.string())),
])


@dataclass(frozen=True)
class IndexConfig:
    """What the listing depends on besides the dataset files."""

    dataset: DatasetRef
    extract: ExtractConfig


def run_index(store: ArtifactStore, dataset: DatasetRef, config: ExtractConfig, *, force: bool = False) -> ArtifactRef:
    """The `scenes` artifact of `dataset` (raises `DatasetError` for an unknown dataset / split or root)."""
    index_config = IndexConfig(dataset=dataset, extract=config)
    code = stage_code_digest(__name__)
    pointer = _pointer_path(store, index_config, code)
    if not force:
        hit = lookup_index(store, dataset, config)
        if hit is not None:
            return hit
    scenes = api.list_scenes(dataset.dataset, dataset.root_path, dataset.split, config)
    paths = _read_paths(dataset.root_path, scenes)
    fingerprint = fingerprint_files(dataset.root_path, paths)

    def compute(folder: Path) -> dict:
        write_table(scenes_table(scenes), folder / SCENES_FILE)
        return {"dataset": dataset.dataset, "split": dataset.split, "n_scenes": len(scenes)}

    ref = store.run(NAME, VERSION, config=index_config, fingerprint=fingerprint, code=code,
                    toolchain=stage_toolchain(__name__), compute=compute,
                    force=force)
    _write_pointer(pointer, paths)
    return ref


def lookup_index(store: ArtifactStore, dataset: DatasetRef, config: ExtractConfig) -> ArtifactRef | None:
    """The valid `scenes` artifact of the last listing when the files it read are unchanged, else None
    (nothing is listed or written)."""
    index_config = IndexConfig(dataset=dataset, extract=config)
    code = stage_code_digest(__name__)
    try:
        paths = json.loads(_pointer_path(store, index_config, code).read_text())["paths"]
    except (OSError, ValueError, KeyError):
        return None
    fingerprint = fingerprint_files(dataset.root_path, paths)
    return store.lookup(NAME, action_key(NAME, VERSION, index_config, {}, fingerprint, code, stage_toolchain(__name__)))


def read_scenes(ref: ArtifactRef) -> list[SceneRecord]:
    table = read_table(ref.file(SCENES_FILE)).to_pylist()
    return [SceneRecord(dataset=row["dataset"], scene_id=row["scene_id"], location=row["location"],
                        n_frames=int(row["n_frames"]), files=tuple(row["files"] or ())) for row in table]


def scenes_table(scenes: list[SceneInfo]) -> pa.Table:
    return pa.table({
        "dataset": [s.dataset for s in scenes],
        "scene_id": [s.scene_id for s in scenes],
        "location": [s.location for s in scenes],
        "n_frames": [int(s.n_frames) for s in scenes],
        "files": [[str(f) for f in s.files] for s in scenes],
    }, schema=SCENES_SCHEMA)


def _read_paths(root: Path, scenes: list[SceneInfo]) -> list[str]:
    """The files the listing read, and every folder between them and the root (entry names)."""
    root = root.absolute()
    paths: set[str] = {str(root)}
    for scene in scenes:
        for name in scene.files:
            path = Path(name) if Path(name).is_absolute() else root / name
            paths.add(str(path))
            for parent in path.parents:
                if parent == root or root not in parent.parents:
                    break
                paths.add(str(parent))
    return sorted(paths)


def _pointer_path(store: ArtifactStore, config: IndexConfig, code: str) -> Path:
    name = sha256_text(canonical_json({"stage": NAME, "version": VERSION, "config": config, "code": code}))
    return store.root / NAME / "pointers" / f"{name}.json"


def _write_pointer(path: Path, paths: list[str]) -> None:
    atomic_write_json(path, {"paths": paths})
