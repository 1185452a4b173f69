"""Records shared by the stages: dataset reference, scene record, failure record, code digests."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from importlib import util as import_util
from pathlib import Path

from histrackmap.datasets.base import SceneInfo


@dataclass(frozen=True)
class DatasetRef:
    """Which dataset a run reads: kind (nuscenes | av2), root folder (absolute), split name."""

    dataset: str
    root: str
    split: str

    @property
    def root_path(self) -> Path:
        return Path(self.root)


@dataclass(frozen=True)
class SceneRecord:
    """One row of the `index` artifact; what the per-scene tasks need to know of their scene."""

    dataset: str
    scene_id: str
    location: str
    n_frames: int
    files: tuple[str, ...] = ()

    def info(self) -> SceneInfo:
        return SceneInfo(dataset=self.dataset, scene_id=self.scene_id, location=self.location,
                         n_frames=self.n_frames, files=self.files)


@dataclass(frozen=True)
class StageFailure:
    """A scene whose stage raised: kept for the report; downstream tasks pass it on unchanged."""

    scene_id: str
    stage: str
    message: str
    detail: str = ""  # traceback, for the log

    def describe(self) -> str:
        return f"{self.stage}: {self.message}"


@lru_cache(maxsize=None)
def code_digest(*modules: str) -> str:
    """sha256 over the Python sources of the given modules or packages (recursively), so that a
    code change in what a stage calls changes its action keys. Missing modules count as absent."""
    digest = hashlib.sha256()
    for name in sorted(modules):
        try:
            spec = import_util.find_spec(name)
        except ModuleNotFoundError:
            spec = None
        if spec is None or spec.origin is None:
            digest.update(f"{name}:absent;".encode())
            continue
        origin = Path(spec.origin)
        files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
        for path in files:
            digest.update(f"{name}:{path.relative_to(origin.parent).as_posix()}:".encode())
            digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()
