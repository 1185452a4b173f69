"""Records shared by the stages: dataset reference, scene record, failure record."""

from __future__ import annotations

from dataclasses import dataclass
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
    store_write: bool = False  # the store could not write (a StoreWriteError): the run fails, exit 3

    def describe(self) -> str:
        return f"{self.stage}: {self.message}"


def describe_error(error: BaseException) -> str:
    """`Type: message` of an exception, as a failure record and the report show it."""
    text = str(error).strip() or repr(error)
    return f"{type(error).__name__}: {text}"
