"""`predict` stage: one scene's `frames` -> `predictions.parquet` with track ids and scores.

Predictors (docs/pipeline.md): `replay` (a file another model wrote), `simulate` (a seeded perception
simulator driven by the GT tracks; never the default outside the demo), `histrackmap` (the
network of docs/model.md). The stage calls each through the one interface
(`histrackmap.predictors.base.Predictor`), built from the run's typed `PredictConfig` by
`PredictConfig.build_predictor()`. Every row the predictor gives is kept (data_specs.predictions); the stage
resolves track ids (`histrackmap.metrics.track_ids.resolve_track_ids`), so evaluate derives none:
- the predictor's own ids win: a table where any row has an id is kept as given;
- a table without any id gets them from `PredictConfig.track_ids`: "maptracker" (MapTracker's
  C-mAP derivation, rows with score > 0.4; the default for `replay`) or "history-map" (our tracker
  on the rows above its thresholds; the default for `simulate`);
- `histrackmap`: the network tracks with its own history maps; no tracker runs after it (rows
  without an id stay untracked detections).
The network runs on `PredictConfig.device` ("cpu", "cuda", or "auto": the worker's GPU when it has
one), loading its checkpoint once per worker process; where it ran is in the manifest (`device`),
not in the key (a GPU gives the CPU's predictions up to float rounding, as thread counts do).
The manifest says how (`track_ids`), and for replay the file's format, how many of the scene's
frames it lacks (`n_frames_missing`) and how many vectors of classes we do not score it held
(`n_pred_skipped`, `pred_skipped` per class name): the report reads them from here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa

import data_specs.predictions
from data_specs.common import read_table, write_table
from histrackmap.types import ROI_60X30, Roi
from pipelines.cache import ArtifactRef, ArtifactStore, sha256_file, sha256_text
from pipelines.stages import extract, gt_tracks
from pipelines.codedigest import stage_code_digest
from pipelines.stages.common import DatasetRef
from pipelines.toolchain import stage_toolchain

if TYPE_CHECKING:  # imported where used: a run that does not simulate or track loads neither
    from histrackmap.predictors.base import Predictor, ScenePredictions
    from histrackmap.predictors.simulate import SimulateConfig
    from histrackmap.tracking import TrackerConfig

NAME = "predict"
VERSION = 1
PREDICTIONS_FILE = "predictions.parquet"
PREDICTORS = ("replay", "simulate", "histrackmap")
DEFAULT_TRACKER = {"replay": "maptracker", "simulate": "history-map"}  # histrackmap: the network's own ids


@dataclass(frozen=True)
class FileRef:
    """An input file outside the store, known to the cache by its content, not its path."""

    path: str
    sha256: str

    @classmethod
    def of(cls, path: str | Path, *, companions: tuple[Path, ...] = ()) -> "FileRef":
        """`companions`: files that belong to it (a checkpoint's JSON sidecar) and enter its digest."""
        path = Path(path).expanduser().absolute()
        for file in (path, *companions):
            if not Path(file).is_file():
                raise FileNotFoundError(f"{file}: no such file")
        digest = sha256_file(path)
        if companions:
            digest = sha256_text(" ".join([digest, *(sha256_file(Path(c)) for c in companions)]))
        return cls(path=str(path), sha256=digest)

    @classmethod
    def of_checkpoint(cls, path: str | Path) -> "FileRef":
        """A HisTrackMap checkpoint: the safetensors weights and their JSON sidecar (config, thresholds).

        The sidecar is `histrackmap.model.checkpoint.sidecar_path` (the weights' path with `.json`), named
        here without importing that module: it imports torch, which the command line then loaded (2-3 s)
        only to name a file (tests/pipelines/test_warm_path.py checks that both agree)."""
        return cls.of(path, companions=(checkpoint_sidecar(path),))

    def cache_identity(self) -> dict[str, str]:
        return {"sha256": self.sha256}


@dataclass(frozen=True)
class PredictConfig:
    """Which predictor, with its own frozen config, and how predictions without ids get them.

    `track_ids`: "maptracker" or "history-map" (see the module docstring); None: the predictor's
    default (replay: maptracker, simulate: history-map). The histrackmap network takes none.
    `tracker`: the history-map tracker's settings. `roi`: the run's ROI (MapTracker's matching
    canvas; the checkpoint must have been trained for it).
    """

    predictor: str
    simulate: SimulateConfig | None = None
    tracker: TrackerConfig | None = None  # the history-map tracker's; None: its defaults
    track_ids: str | None = None
    predictions: FileRef | None = None  # replay
    trust_pickle: bool = False  # replay: allow pickled prediction files
    checkpoint: FileRef | None = None  # histrackmap
    roi: Roi = ROI_60X30  # histrackmap: the checkpoint must have been trained for this ROI
    device: str = "cpu"  # histrackmap: "cpu", "cuda[:N]" or "auto" (the worker's GPU if any); not in the key

    def __post_init__(self) -> None:
        if self.predictor not in PREDICTORS:
            raise ValueError(f"unknown predictor {self.predictor!r} (known: {', '.join(PREDICTORS)})")
        if self.predictor == "replay" and self.predictions is None:
            raise ValueError("the replay predictor needs a predictions file (--predictions FILE)")
        if self.predictor == "histrackmap" and self.checkpoint is None:
            raise ValueError("the histrackmap predictor needs a model checkpoint (--checkpoint FILE)")
        if self.predictor == "simulate" and self.simulate is None:
            raise ValueError("the simulate predictor needs a SimulateConfig")
        from histrackmap.metrics.track_ids import check_tracker

        check_tracker(self.track_ids)
        if self.predictor == "histrackmap" and self.track_ids is not None:
            raise ValueError("the histrackmap network tracks its predictions itself: a tracker applies to replay and "
                             f"simulate only (got {self.track_ids!r})")
        if self.device not in ("cpu", "cuda", "auto") and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be cpu, cuda, cuda:N or auto, got {self.device!r}")
        if self.track_ids is None and self.predictor in DEFAULT_TRACKER:
            object.__setattr__(self, "track_ids", DEFAULT_TRACKER[self.predictor])  # explicit in the cache key

    @property
    def needs_gt(self) -> bool:
        return self.predictor == "simulate"

    def cache_identity(self) -> dict[str, Any]:
        """Every field but `device` (where the network runs is not what it predicts)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "device"}

    def build_predictor(self, *, threads: int | None = None) -> Predictor:
        """The predictor this config names, built from its typed settings (the one place a name picks
        one; each import only when used: torch for the network only). `threads`: the network's torch
        threads (a Dask worker's; None: the process's)."""
        if self.predictor == "simulate":
            from histrackmap.predictors.simulate import SimulatePredictor

            if self.simulate is None:  # __post_init__ refuses it before
                raise ValueError("the simulate predictor needs a SimulateConfig")
            return SimulatePredictor(self.simulate)
        if self.predictor == "replay":
            from histrackmap.predictors.replay import ReplayPredictor

            if self.predictions is None:  # __post_init__ refuses it before
                raise ValueError("the replay predictor needs a predictions file")
            return ReplayPredictor(Path(self.predictions.path), trust_pickle=self.trust_pickle)
        from histrackmap.model.predictor import NetworkPredictor

        if self.checkpoint is None:  # __post_init__ refuses it before
            raise ValueError("the histrackmap predictor needs a model checkpoint")
        return NetworkPredictor(Path(self.checkpoint.path), roi=self.roi, device=self.device, threads=threads)


def run_predict(store: ArtifactStore, extracted: ArtifactRef, gt: ArtifactRef | None, config: PredictConfig, *,
                dataset: DatasetRef | None = None, force: bool = False) -> ArtifactRef:
    """`gt` (the gt_tracks artifact) is read by `simulate` only; `dataset` (image root) by `histrackmap`."""
    inputs: dict[str, ArtifactRef] = {"extract": extracted}
    if config.needs_gt:
        if gt is None:
            raise ValueError("the simulate predictor needs the gt_tracks artifact")
        inputs["gt_tracks"] = gt

    def compute(folder: Path) -> dict:
        from histrackmap.metrics.track_ids import resolve_track_ids

        frames = extract.read_frames(extracted)
        made = _predict(frames, gt, config, dataset)
        predictions, how = resolve_track_ids(frames, made.predictions, config.track_ids, roi=config.roi,
                                             history_map=config.tracker)
        scene_id = extracted.meta.get("scene_id")
        predictions = data_specs.predictions.validate(predictions, source=f"scene {scene_id} {PREDICTIONS_FILE}")
        write_table(predictions, folder / PREDICTIONS_FILE)
        n_tracked = predictions.num_rows - predictions.column("track_id").null_count
        return {"scene_id": scene_id, "predictor": config.predictor, "n_predictions": predictions.num_rows,
                "n_tracked": n_tracked, "track_ids": how, "tracked_by_history_map": how == "history-map",
                "n_frames_missing": 0, "n_pred_skipped": 0, **made.notes}

    # the image root matters to the network only, and only through the scene's files (in `extract`)
    return store.run(NAME, VERSION, config=config, inputs=inputs, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__),
                     compute=compute, force=force)


def _predict(frames: pa.Table, gt: ArtifactRef | None, config: PredictConfig,
             dataset: DatasetRef | None) -> ScenePredictions:
    """The scene's predictions by the predictor `config` names, through the one interface."""
    from histrackmap.predictors.base import SceneInputs

    predictor = config.build_predictor(threads=_worker_threads())
    if predictor.needs_gt and gt is None:  # run_predict refuses it before
        raise ValueError(f"the {predictor.name} predictor needs the gt_tracks artifact")
    scene = SceneInputs(frames, gt_instances=gt_tracks.read_gt(gt) if predictor.needs_gt and gt is not None else None,
                        dataroot=dataset.root_path if dataset is not None else None)
    return predictor.predict_scene(scene)


def _worker_threads() -> int | None:
    """Inside a Dask worker, the worker's threads (torch gets those, not every core of the machine)."""
    try:
        from distributed import get_worker

        return max(1, int(get_worker().state.nthreads))
    except (ImportError, ValueError):  # not running in a distributed worker
        return None


def checkpoint_sidecar(path: str | Path) -> Path:
    """The JSON sidecar of a HisTrackMap checkpoint (`histrackmap.model.checkpoint.sidecar_path`)."""
    return Path(path).expanduser().absolute().with_suffix(".json")


def read_predictions(ref: ArtifactRef) -> pa.Table:
    return read_table(ref.file(PREDICTIONS_FILE))
