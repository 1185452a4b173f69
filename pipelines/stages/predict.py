"""`predict` stage: one scene's `frames` -> `predictions.parquet` with track ids and scores.

Predictors (pipeline.md): `replay` (a file another model wrote), `simulate` (a seeded perception
simulator driven by the GT tracks; never the default outside the demo), `histrackmap` (the
network of model.md). Predictions that come without track ids get them from the history-map
tracker (`histrackmap.tracking.track_scene`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

import data_specs.predictions
from data_specs.common import read_table, write_table
from pipelines.cache import ArtifactRef, ArtifactStore, sha256_file
from pipelines.stages import extract, gt_tracks
from pipelines.stages.common import DatasetRef, code_digest

NAME = "predict"
VERSION = 1
PREDICTIONS_FILE = "predictions.parquet"
PREDICTORS = ("replay", "simulate", "histrackmap")
CODE_MODULES = ("histrackmap.predictors", "histrackmap.tracking", "histrackmap.geometry", "histrackmap.model",
                "data_specs", "pipelines.stages.predict")


@dataclass(frozen=True)
class FileRef:
    """An input file outside the store, known to the cache by its content, not its path."""

    path: str
    sha256: str

    @classmethod
    def of(cls, path: str | Path) -> "FileRef":
        path = Path(path).expanduser().absolute()
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file")
        return cls(path=str(path), sha256=sha256_file(path))

    def cache_identity(self) -> dict[str, str]:
        return {"sha256": self.sha256}


@dataclass(frozen=True)
class PredictConfig:
    """Which predictor, with its own frozen config. `tracker` serves predictions without ids."""

    predictor: str
    simulate: Any = None  # histrackmap.predictors.simulate.SimulateConfig
    tracker: Any = None  # histrackmap.tracking.TrackerConfig; None: its defaults
    predictions: FileRef | None = None  # replay
    trust_pickle: bool = False  # replay: allow pickled prediction files
    checkpoint: FileRef | None = None  # histrackmap

    def __post_init__(self) -> None:
        if self.predictor not in PREDICTORS:
            raise ValueError(f"unknown predictor {self.predictor!r} (known: {', '.join(PREDICTORS)})")
        if self.predictor == "replay" and self.predictions is None:
            raise ValueError("the replay predictor needs a predictions file (--predictions FILE)")
        if self.predictor == "histrackmap" and self.checkpoint is None:
            raise ValueError("the histrackmap predictor needs a model checkpoint (--checkpoint FILE)")
        if self.predictor == "simulate" and self.simulate is None:
            raise ValueError("the simulate predictor needs a SimulateConfig")

    @property
    def needs_gt(self) -> bool:
        return self.predictor == "simulate"


def run_predict(store: ArtifactStore, extracted: ArtifactRef, gt: ArtifactRef | None, config: PredictConfig, *,
                dataset: DatasetRef | None = None, force: bool = False) -> ArtifactRef:
    """`gt` (the gt_tracks artifact) is read by `simulate` only; `dataset` (image root) by `histrackmap`."""
    if config.needs_gt and gt is None:
        raise ValueError("the simulate predictor needs the gt_tracks artifact")
    inputs = {"extract": extracted} | ({"gt_tracks": gt} if config.needs_gt else {})

    def compute(folder: Path) -> dict:
        frames = extract.read_frames(extracted)
        predictions, extra = _predict(frames, gt, config, dataset)
        tracked = predictions.column("track_id").null_count > 0
        if tracked:
            from histrackmap.tracking import TrackerConfig, track_scene

            predictions = track_scene(frames, predictions, config.tracker or TrackerConfig())
        scene_id = extracted.meta.get("scene_id")
        predictions = data_specs.predictions.validate(predictions, source=f"scene {scene_id} {PREDICTIONS_FILE}")
        write_table(predictions, folder / PREDICTIONS_FILE)
        return {"scene_id": scene_id, "predictor": config.predictor, "n_predictions": predictions.num_rows,
                "tracked_by_history_map": bool(tracked), **extra}

    # the image root matters to the network only, and only through the scene's files (in `extract`)
    return store.run(NAME, VERSION, config=config, inputs=inputs, code=code_digest(*CODE_MODULES),
                     compute=compute, force=force)


def _predict(frames: pa.Table, gt: ArtifactRef | None, config: PredictConfig,
             dataset: DatasetRef | None) -> tuple[pa.Table, dict[str, Any]]:
    """The predictor's table and what the manifest should say about it."""
    if config.predictor == "simulate":
        from histrackmap.predictors.simulate import simulate_scene

        return simulate_scene(frames, gt_tracks.read_gt(gt), config.simulate), {}
    if config.predictor == "replay":
        from histrackmap.predictors.replay import replay_scene

        result = replay_scene(Path(config.predictions.path), frames, trust_pickle=config.trust_pickle)
        return result.predictions, {"source_format": result.source_format,
                                    "n_missing_frames": result.n_missing_frames}
    from histrackmap.predictors.histrackmap import predict_scene

    if dataset is None:
        raise ValueError("the histrackmap predictor needs the dataset root (camera images)")
    return predict_scene(frames, dataset.root_path, Path(config.checkpoint.path)), {}


def read_predictions(ref: ArtifactRef) -> pa.Table:
    return read_table(ref.file(PREDICTIONS_FILE))
