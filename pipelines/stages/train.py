"""`train` stage: the extracted training scenes of one dataset -> a HisTrackMap checkpoint.

One task (it uses every core it is given): the network of `TrainStageConfig.model`, initialised
with its seed, trained through the stages of `schedule` in order (each continues from the last),
validated on the held-out scenes after each stage (and every `val_every` steps) with mAP, C-mAP and
G-mAP on the network's own track ids. The artifact holds `model.safetensors` with its sidecar
`model.json`, which records how it was made (training data fingerprint: the bytes, equal on
machines of the same arithmetic; the data's recipe, equal on every machine, and that arithmetic
(`pipelines.provenance`); schedule, seed, threads, torch version, code digest, the losses of the
first steps, the validation curve), and `learning.json` (the loss and validation curves of every stage).

The key covers the training and validation scenes' artifacts (`extract` frames, `gt_tracks` GT),
the model and training config, the code and the seed; the image root enters only through those
scenes' files, as for `predict`.
"""

from __future__ import annotations

import logging
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from histrackmap.fileio import atomic_write_json
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.stages import extract, gt_tracks
from pipelines.codedigest import stage_code_digest
from pipelines.provenance import arithmetic_digest, data_recipe
from pipelines.stages.common import DatasetRef
from pipelines.toolchain import stage_toolchain

log = logging.getLogger(__name__)

NAME = "train"
VERSION = 1
WEIGHTS_FILE = "model.safetensors"
LEARNING_FILE = "learning.json"
PROBE_STEPS = 2  # the losses of the first steps, recorded so a re-run can check the weights' origin


@dataclass(frozen=True)
class TrainStageConfig:
    """The network and its schedule. `model`: a ModelConfig; `schedule`: TrainConfig per stage."""

    model: Any
    schedule: tuple[Any, ...]
    threads: int = 2  # torch CPU threads (reductions, hence the bits of the weights, depend on it)
    val_metrics: tuple[str, ...] = ("map", "cmap", "gmap")
    seed: int = 0  # initial weights

    def __post_init__(self) -> None:
        if not self.schedule:
            raise ValueError("TrainStageConfig needs at least one training stage")
        if self.threads < 1:
            raise ValueError(f"TrainStageConfig.threads must be >= 1, got {self.threads}")


ScenePair = tuple[ArtifactRef, ArtifactRef]  # (extract, gt_tracks) of one scene


def run_train(store: ArtifactStore, scenes: list[ScenePair], held_out: list[ScenePair], dataset: DatasetRef,
              config: TrainStageConfig, *, force: bool = False) -> ArtifactRef:
    """Train on `scenes` (images under `dataset.root`), validate on `held_out`."""
    if not scenes:
        raise ValueError(f"no training scene for {dataset.dataset}/{dataset.split}")

    def compute(folder: Path) -> dict:
        return _train(folder, scenes, held_out, dataset, config)

    inputs = {"scenes": [ref for pair in sorted(scenes, key=_scene_of) for ref in pair],
              "held_out": [ref for pair in sorted(held_out, key=_scene_of) for ref in pair]}
    return store.run(NAME, VERSION, config=config, inputs=inputs, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__), compute=compute,
                     force=force)


def _scene_of(pair: ScenePair) -> str:
    return str(pair[0].meta.get("scene_id"))


def _files(pair: ScenePair) -> tuple[str, Path, Path]:
    return _scene_of(pair), pair[0].file(extract.FRAMES_FILE), pair[1].file(gt_tracks.GT_FILE)


def _train(folder: Path, scenes: list[ScenePair], held_out: list[ScenePair], dataset: DatasetRef,
           config: TrainStageConfig) -> dict[str, Any]:
    import torch

    from histrackmap.training.data import files_fingerprint
    from histrackmap.training.loader import SAMPLER_VERSION
    from histrackmap.model.model import HisTrackMap
    from histrackmap.training.training import train
    from histrackmap.training.validation import ValidationScenes, validate

    files = sorted((_files(pair) for pair in scenes), key=lambda entry: entry[0])
    model, cache = initial_network(files, dataset.root_path, config)
    fingerprint = files_fingerprint(files)
    validation = None
    if held_out:
        val_files = [_files(pair)[1:] for pair in sorted(held_out, key=_scene_of)]
        val_scenes = ValidationScenes.from_files(val_files, dataset.root_path)

        def validation(network: HisTrackMap) -> dict:
            return validate(network, val_scenes, metrics=config.val_metrics)

    made_by = {"dataset": dataset.dataset, "split": dataset.split, "scenes": [name for name, _, _ in files],
               "seed": config.seed, "threads": config.threads, "torch": torch.__version__,
               "python": platform.python_version(), "code": stage_code_digest(__name__),
               "schedule": [stage.to_json() for stage in config.schedule], "sampler": SAMPLER_VERSION,
               "data_recipe": data_recipe(scenes, dataset.root_path), "arithmetic": arithmetic_digest()}
    curves: list[dict[str, Any]] = []
    out = folder / WEIGHTS_FILE
    for stage in config.schedule:
        log.info("train %s: stage %d, %d steps x %d clips", dataset.dataset, stage.stage, stage.steps,
                 stage.clips_per_step)
        result = train(model, cache, stage, out, fingerprint=fingerprint,
                       validation=validation if stage.stage != 1 else None,
                       extra={"made_by": made_by})
        curves.append({"stage": stage.stage, "steps": result.steps, "validation": result.validation,
                       "seconds": result.seconds, "kept_step": result.kept_step})
        _rewrite_sidecar_extra(out, made_by, curves)
    atomic_write_json(folder / LEARNING_FILE, {"made_by": made_by, "stages": curves}, indent=1)
    _drop_training_state(out)  # the artifact ships weights; resuming happens inside one task
    last = next((c["validation"][-1] for c in reversed(curves) if c["validation"]), {})
    return {"dataset": dataset.dataset, "n_scenes": len(cache.scenes), "fingerprint": fingerprint,
            "validation": {k: v for k, v in last.items() if isinstance(v, float)}}


def _drop_training_state(out: Path) -> None:
    """Delete the optimizer state and its mention in the sidecar (which names only files it ships)."""
    import json

    from histrackmap.model.checkpoint import sidecar_path, training_state_path

    training_state_path(out).unlink(missing_ok=True)
    path = sidecar_path(out)
    document = json.loads(path.read_text())
    for key in ("training_state", "training_state_sha256"):
        document["extra"].pop(key, None)
    atomic_write_json(path, document, indent=2, trailing_newline=True)


def initial_network(files: list[tuple[str, Path, Path]], root: Path, config: TrainStageConfig) -> tuple[Any, Any]:
    """The untrained network of `config` (torch seeded, threads set) and the frame cache of the training
    scenes `(scene id, frames file, gt file)` (images under `root`), as the stage starts training."""
    import torch

    from histrackmap.training.data import SceneFrameCache, TrainingScene
    from histrackmap.model.model import HisTrackMap

    torch.set_num_threads(config.threads)
    training = [TrainingScene.from_files(frames, gt) for _, frames, gt in files]
    torch.manual_seed(config.seed)
    model = HisTrackMap(config.model)
    return model, SceneFrameCache([scene for scene in training if scene.frames], root, model.config)


def probe_losses(files: list[tuple[str, Path, Path]], root: Path, config: TrainStageConfig, folder: Path) -> list[float]:
    """The total losses of the first `PROBE_STEPS` steps of the schedule, trained as the stage trains
    (what its sidecar records as `probe_losses`); `folder` is scratch space."""
    from histrackmap.training.data import files_fingerprint
    from histrackmap.training.training import train

    model, cache = initial_network(files, root, config)
    result = train(model, cache, config.schedule[0], Path(folder) / WEIGHTS_FILE, fingerprint=files_fingerprint(files),
                   stop_after=PROBE_STEPS)
    return [float(step["total"]) for step in result.steps]


def _rewrite_sidecar_extra(out: Path, made_by: dict[str, Any], curves: list[dict[str, Any]]) -> None:
    """Record the whole schedule's validation curve and the first steps' losses in the sidecar."""
    import json

    from histrackmap.model.checkpoint import sidecar_path

    path = sidecar_path(out)
    document = json.loads(path.read_text())
    document["extra"]["made_by"] = made_by
    document["extra"]["probe_losses"] = [float(step["total"]) for step in curves[0]["steps"][:PROBE_STEPS]]
    document["extra"]["validation"] = [{"stage": c["stage"], **v} for c in curves for v in c["validation"]]
    document["extra"]["train_seconds"] = round(sum(c["seconds"] for c in curves), 1)
    document["extra"]["schedule_stages"] = [c["stage"] for c in curves]
    atomic_write_json(path, document, indent=2, trailing_newline=True)


__all__ = ["LEARNING_FILE", "NAME", "PROBE_STEPS", "TrainStageConfig", "VERSION", "WEIGHTS_FILE", "initial_network",
           "probe_losses", "run_train"]
