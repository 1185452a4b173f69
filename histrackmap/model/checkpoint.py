"""Checkpoints: safetensors weights plus a JSON sidecar; nothing is ever unpickled.

A checkpoint `model.safetensors` has

- `model.safetensors`: the network's `state_dict` (persistent parameters and buffers);
- `model.json` (sidecar): format / version, the `ModelConfig`, class names, ROI and BEV grid, the
  training data fingerprint, the training step, and the sha256 of the weights file (a sidecar that
  does not belong to its weights is refused);
- optionally `model.train.safetensors`: the resumable training state, complete on its own — the
  weights again (`model.<name>`, with the config as metadata), every optimizer tensor
  (`state.<param>.<name>`), every training process's torch RNG (`rng.<rank>.torch`, and
  `rng.<rank>.cuda` on a GPU), with the optimizer's param groups, scalar state and the trainer's
  own state as JSON in the safetensors metadata. It is written first: a run killed while saving
  leaves either the old or the new training state whole, whatever became of the other two files.

Loading checks that each file *is* a safetensors file (8-byte header length, then a JSON header)
before reading it, so a pickle or `torch.save` archive is refused with a clear message; weights are
read by `safetensors.torch.load_file`, never by `torch.load`. All writes are atomic (`histrackmap.fileio`);
the sidecar is written last.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save

from histrackmap.fileio import atomic_write_bytes, atomic_write_json, sha256_file
from histrackmap.model.config import ModelConfig
from histrackmap.model.model import HisTrackMap
from histrackmap.types import MapClass, Roi

FORMAT = "histrackmap-checkpoint"
VERSION = 1
_MAX_HEADER_BYTES = 100 * 1024 * 1024


class CheckpointError(ValueError):
    """A checkpoint file is missing, not safetensors, or does not fit its sidecar; names the file."""


@dataclass(frozen=True)
class CheckpointInfo:
    """The sidecar's content."""

    config: ModelConfig
    data_fingerprint: str
    step: int = 0
    classes: tuple[str, ...] = tuple(c.label for c in MapClass)
    weights_sha256: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def roi(self) -> Roi:
        return self.config.roi

    def to_json(self) -> dict[str, Any]:
        grid = self.config.grid
        return {"format": FORMAT, "version": VERSION, "config": self.config.to_dict(), "classes": list(self.classes),
                "roi": {"x_extent_m": self.roi.x_extent_m, "y_extent_m": self.roi.y_extent_m},
                "bev_grid": {"cell_m": grid.cell_m, "height": grid.height, "width": grid.width},
                "training_data_fingerprint": self.data_fingerprint, "step": self.step,
                "weights_sha256": self.weights_sha256, "extra": self.extra}


def sidecar_path(weights_path: Path) -> Path:
    return Path(weights_path).with_suffix(".json")


def training_state_path(weights_path: Path) -> Path:
    weights_path = Path(weights_path)
    return weights_path.with_name(weights_path.stem + ".train.safetensors")


# ---- writing ----------------------------------------------------------------------------------------
def _save_tensors(tensors: dict[str, torch.Tensor], target: Path, metadata: dict[str, str]) -> str:
    """Write the tensors as safetensors (atomically); returns the sha256 of the bytes written."""
    data = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata=metadata)
    atomic_write_bytes(target, data)
    return hashlib.sha256(data).hexdigest()


def save_checkpoint(path: Path, model: HisTrackMap, *, data_fingerprint: str, step: int = 0,
                    optimizer: torch.optim.Optimizer | None = None, trainer_state: dict[str, Any] | None = None,
                    extra: dict[str, Any] | None = None,
                    rng_states: list[dict[str, torch.Tensor]] | None = None) -> CheckpointInfo:
    """Write the training state when `optimizer` is given (`rng_states`: every rank's, see
    `save_training_state`), then the weights and the sidecar; returns the sidecar."""
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"{path}: a checkpoint path must end in .safetensors")
    extra = dict(extra or {})
    if optimizer is not None:
        extra["training_state"] = training_state_path(path).name
        extra["training_state_sha256"] = save_training_state(training_state_path(path), optimizer,
                                                             trainer_state or {}, model=model, rng_states=rng_states)
    weights_sha256 = _save_tensors(dict(model.state_dict()), path, {"format": FORMAT})
    info = CheckpointInfo(config=model.config, data_fingerprint=data_fingerprint, step=int(step),
                          weights_sha256=weights_sha256, extra=extra)
    atomic_write_json(sidecar_path(path), info.to_json(), indent=2, trailing_newline=True)
    return info


def save_training_state(path: Path, optimizer: torch.optim.Optimizer, trainer_state: dict[str, Any], *,
                        model: HisTrackMap | None = None,
                        rng_states: list[dict[str, torch.Tensor]] | None = None) -> str:
    """Optimizer tensors, RNG states (and `model`'s weights) as safetensors; param groups, scalars,
    the model config and `trainer_state` as metadata. `rng_states`: per rank, `{"torch": ..., "cuda": ...}`
    (default: this process's torch generator as rank 0's).

    Returns the sha256 of the file written."""
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    for rank, generators in enumerate(rng_states if rng_states is not None else [{"torch": torch.get_rng_state()}]):
        for name, value in generators.items():
            tensors[f"rng.{rank}.{name}"] = value
    if model is not None:
        tensors.update({f"model.{name}": value for name, value in model.state_dict().items()})
    scalars: dict[str, dict[str, Any]] = {}
    for param_id, values in state["state"].items():
        for name, value in values.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{param_id}.{name}"] = value
            else:
                scalars.setdefault(str(param_id), {})[name] = value
    metadata = {"format": FORMAT + "-training", "param_groups": json.dumps(state["param_groups"]),
                "scalars": json.dumps(scalars), "trainer": json.dumps(trainer_state)}
    if model is not None:
        metadata["model_config"] = json.dumps(model.config.to_dict())
    return _save_tensors(tensors, Path(path), metadata)


# ---- reading ------------------------------------------------------------------------------------
def check_safetensors(path: Path) -> None:
    """Raise CheckpointError unless `path` starts like a safetensors file (refuses pickles)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    with open(path, "rb") as handle:
        head = handle.read(9)
    size = path.stat().st_size
    if len(head) == 9:
        (header_bytes,) = struct.unpack("<Q", head[:8])
        if header_bytes <= min(_MAX_HEADER_BYTES, size - 8) and head[8:9] == b"{":
            return  # a safetensors header (whose length may well start with the byte 0x80)
    if head[:2] == b"PK" or head[:1] == b"\x80":  # torch.save zip archive / pickle protocol >= 2
        raise CheckpointError(f"{path}: is a pickle / torch.save file; only safetensors checkpoints are loaded "
                              "(pickles can run code and are never unpickled)")
    if len(head) < 9:
        raise CheckpointError(f"{path}: too short to be a safetensors file")
    raise CheckpointError(f"{path}: not a safetensors file (bad header); refusing to load it")


def read_sidecar(path: Path) -> CheckpointInfo:
    side = sidecar_path(path)
    if not side.is_file():
        raise CheckpointError(f"{path}: its sidecar {side.name} is missing (config, classes, ROI)")
    try:
        data = json.loads(side.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{side}: not valid JSON ({error})") from None
    if data.get("format") != FORMAT:
        raise CheckpointError(f"{side}: format is {data.get('format')!r}, expected {FORMAT!r}")
    if int(data.get("version", -1)) > VERSION:
        raise CheckpointError(f"{side}: checkpoint version {data.get('version')} is newer than this code ({VERSION})")
    try:
        config = ModelConfig.from_dict(data["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{side}: bad config ({error})") from None
    classes = tuple(data.get("classes", ()))
    expected = tuple(c.label for c in MapClass)
    if classes != expected:
        raise CheckpointError(f"{side}: classes {list(classes)} differ from this code's {list(expected)}")
    return CheckpointInfo(config=config, data_fingerprint=str(data.get("training_data_fingerprint", "")),
                          step=int(data.get("step", 0)), classes=classes,
                          weights_sha256=str(data.get("weights_sha256", "")), extra=dict(data.get("extra", {})))


def load_checkpoint(path: Path, *, device: str | torch.device = "cpu") -> tuple[HisTrackMap, CheckpointInfo]:
    """The network (in eval mode) and its sidecar. Raises CheckpointError."""
    path = Path(path)
    check_safetensors(path)
    info = read_sidecar(path)
    if info.weights_sha256 and info.weights_sha256 != sha256_file(path):
        raise CheckpointError(f"{path}: weights do not match the sidecar {sidecar_path(path).name} (sha256 differs)")
    model = HisTrackMap(info.config)
    try:
        missing, unexpected = model.load_state_dict(load_file(str(path), device="cpu"), strict=False)
    except RuntimeError as error:  # shape mismatches
        raise CheckpointError(f"{path}: weights do not fit the sidecar's config ({error})") from None
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not fit the config: missing {missing[:5]}, unexpected {unexpected[:5]}")
    return model.to(device).eval(), info


def _read_training_state(path: Path, prefix: str = "") -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    """(metadata, the tensors whose names start with `prefix`) of a training state file."""
    path = Path(path)
    check_safetensors(path)
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata() or {}
        tensors = {key: handle.get_tensor(key) for key in handle.keys() if key.startswith(prefix)}
    if metadata.get("format") != FORMAT + "-training":
        raise CheckpointError(f"{path}: not a histrackmap training state")
    return metadata, tensors


def training_state_config(path: Path) -> ModelConfig | None:
    """The network config a training state was written with (its metadata only: no tensor is read);
    None for a state written without the weights."""
    path = Path(path)
    check_safetensors(path)
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata() or {}
    if metadata.get("format") != FORMAT + "-training":
        raise CheckpointError(f"{path}: not a histrackmap training state")
    if "model_config" not in metadata:
        return None
    try:
        return ModelConfig.from_dict(json.loads(metadata["model_config"]))
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: its model config is not valid ({error})") from None


def load_training_state(path: Path, optimizer: torch.optim.Optimizer, *, rank: int = 0,
                        device: str | torch.device = "cpu", model: HisTrackMap | None = None) -> dict[str, Any]:
    """Restore the optimizer and `rank`'s torch RNG (CPU, and CUDA on `device` a GPU) from a
    `.train.safetensors` file, and `model`'s weights where the state holds them (one read of the
    file); returns the trainer state."""
    path = Path(path)
    metadata, tensors = _read_training_state(path)
    weights = {key[len("model."):]: value for key, value in tensors.items() if key.startswith("model.")}
    if model is not None and weights:
        try:
            model.load_state_dict(weights)
        except RuntimeError as error:
            raise CheckpointError(f"{path}: its weights do not fit this network ({error})") from None
    scalars = json.loads(metadata.get("scalars", "{}"))
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("state."):
            _, param_id, name = key.split(".", 2)
            state.setdefault(int(param_id), {})[name] = value
    for param_id, values in scalars.items():
        state.setdefault(int(param_id), {}).update(values)
    param_groups = json.loads(metadata["param_groups"])
    for group in param_groups:
        if "betas" in group:
            group["betas"] = tuple(group["betas"])
    try:
        optimizer.load_state_dict({"state": state, "param_groups": param_groups})
    except (ValueError, KeyError) as error:
        raise CheckpointError(f"{path}: training state does not fit this optimizer ({error})") from None
    generators = {key.split(".", 2)[2]: value for key, value in tensors.items() if key.startswith(f"rng.{rank}.")}
    if "rng.torch" in tensors and rank == 0:  # written before per-rank states
        generators["torch"] = tensors["rng.torch"]
    if "torch" in generators:
        torch.set_rng_state(generators["torch"])
    if "cuda" in generators and torch.device(device).type == "cuda":
        torch.cuda.set_rng_state(generators["cuda"], torch.device(device))
    return json.loads(metadata.get("trainer", "{}"))
