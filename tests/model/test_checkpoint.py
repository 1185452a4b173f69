"""Checkpoints: identical outputs after a round trip, the sidecar's content, pickles refused."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from histrackmap.model.checkpoint import (
    CheckpointError, load_checkpoint, load_training_state, save_checkpoint, sha256_file, sidecar_path,
    training_state_path,
)
from histrackmap.model.config import ModelConfig
from histrackmap.model.model import FrameInputs, HisTrackMap, TrackState


def _run(model: HisTrackMap, config: ModelConfig, cameras: torch.Tensor) -> torch.Tensor:
    torch.manual_seed(3)
    images = torch.randn(2, 3, config.image_height, config.image_width)
    with torch.no_grad():
        output, state, _ = model(FrameInputs(images, cameras, np.eye(4)), TrackState.empty(config))
        second, _, _ = model(FrameInputs(images, cameras, np.eye(4)), state)
    return torch.cat([output.decoder.points.flatten(), second.decoder.logits.flatten()])


def test_round_trip_gives_identical_outputs_and_sidecar(tmp_path: Path, config: ModelConfig, make_cameras) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config).eval()
    path = tmp_path / "model.safetensors"
    info = save_checkpoint(path, model, data_fingerprint="abc123", step=17)
    loaded, loaded_info = load_checkpoint(path)
    assert torch.equal(_run(model, config, make_cameras(2)), _run(loaded, config, make_cameras(2)))
    assert loaded.config == config and not loaded.training
    sidecar = json.loads(sidecar_path(path).read_text())
    assert sidecar["format"] == "histrackmap-checkpoint" and sidecar["version"] == 1
    assert sidecar["config"] == config.to_dict()
    assert sidecar["classes"] == ["ped_crossing", "divider", "boundary"]
    assert sidecar["roi"] == {"x_extent_m": 60.0, "y_extent_m": 30.0}
    assert sidecar["bev_grid"] == {"cell_m": 3.0, "height": 10, "width": 20}
    assert sidecar["training_data_fingerprint"] == "abc123" and sidecar["step"] == 17
    assert sidecar["weights_sha256"] == sha256_file(path) == info.weights_sha256
    assert loaded_info.data_fingerprint == "abc123" and loaded_info.step == 17
    assert not list(tmp_path.glob("*.tmp"))  # atomic writes leave no temporary file


class _Payload:
    """Unpickling this object creates a marker file (what a malicious checkpoint could do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (Path.touch, (self.marker,))


@pytest.mark.parametrize("writer", ["torch.save", "pickle"])
def test_a_pickle_is_refused_without_unpickling(tmp_path: Path, config: ModelConfig, writer: str) -> None:
    model = HisTrackMap(config)
    good = tmp_path / "good.safetensors"
    save_checkpoint(good, model, data_fingerprint="x")
    bad = tmp_path / "bad.safetensors"
    marker = tmp_path / "unpickled"
    payload = {"weights": _Payload(marker)}
    if writer == "torch.save":
        torch.save(payload, bad)
    else:
        bad.write_bytes(pickle.dumps(payload))
    sidecar = json.loads(sidecar_path(good).read_text())
    sidecar["weights_sha256"] = ""
    sidecar_path(bad).write_text(json.dumps(sidecar))
    with pytest.raises(CheckpointError, match="pickle"):
        load_checkpoint(bad)
    assert not marker.exists()


def test_weights_that_do_not_match_the_sidecar_are_refused(tmp_path: Path, config: ModelConfig) -> None:
    path = tmp_path / "model.safetensors"
    save_checkpoint(path, HisTrackMap(config), data_fingerprint="x")
    other = tmp_path / "other.safetensors"
    save_checkpoint(other, HisTrackMap(config), data_fingerprint="x")
    other.replace(path)  # weights swapped under the sidecar
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(path)
    sidecar_path(tmp_path / "other.safetensors").replace(sidecar_path(path))
    load_checkpoint(path)
    sidecar_path(path).unlink()
    with pytest.raises(CheckpointError, match="sidecar"):
        load_checkpoint(path)


def test_training_state_resumes_the_optimizer(tmp_path: Path, config: ModelConfig) -> None:
    torch.manual_seed(0)
    model = HisTrackMap(config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    loss = sum(p.square().sum() for p in model.decoder.parameters())
    loss.backward()
    optimizer.step()
    path = tmp_path / "model.safetensors"
    save_checkpoint(path, model, data_fingerprint="x", step=1, optimizer=optimizer, trainer_state={"step": 1})
    assert training_state_path(path).name == "model.train.safetensors"
    resumed_model, _ = load_checkpoint(path)
    resumed = torch.optim.AdamW(resumed_model.parameters(), lr=5.0)
    assert load_training_state(training_state_path(path), resumed) == {"step": 1}
    original, restored = optimizer.state_dict(), resumed.state_dict()
    assert restored["param_groups"][0]["lr"] == 1e-3
    assert original["state"].keys() == restored["state"].keys()
    for key, values in original["state"].items():
        for name, value in values.items():
            assert torch.equal(value, restored["state"][key][name])
    with pytest.raises(CheckpointError, match="pickle"):
        torch.save(optimizer.state_dict(), training_state_path(path))
        load_training_state(training_state_path(path), resumed)


def test_a_safetensors_header_whose_length_starts_with_byte_0x80_is_not_taken_for_a_pickle(tmp_path: Path) -> None:
    from safetensors.torch import save

    from histrackmap.model.checkpoint import check_safetensors

    for pad in range(64):  # the header length (first 8 bytes, little-endian) of one of these ends in 0x80
        data = save({"w": torch.zeros(3)}, metadata={"pad": "x" * pad})
        if data[0] == 0x80:
            break
    else:
        pytest.fail("no header length with a low byte 0x80")
    path = tmp_path / "w.safetensors"
    path.write_bytes(data)
    check_safetensors(path)  # no error
    path.write_bytes(pickle.dumps({"w": [0.0] * 3}))
    with pytest.raises(CheckpointError, match="pickle"):
        check_safetensors(path)
