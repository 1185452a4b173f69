"""The predict stage calls every predictor through the one interface (`histrackmap.predictors.base.Predictor`):
`PredictConfig.build_predictor` turns the run's typed config into it, the stage knows nothing else."""

from __future__ import annotations

from pathlib import Path

from histrackmap.model.predictor import NetworkPredictor
from histrackmap.predictors.base import Predictor
from histrackmap.predictors.replay import ReplayPredictor
from histrackmap.predictors.simulate import SimulatePredictor, noise_level
from histrackmap.types import ROI_100X50
from pipelines.stages import predict
from pipelines.stages.predict import FileRef, PredictConfig


def test_each_config_builds_its_predictor_with_its_settings(tmp_path: Path) -> None:
    predictions = tmp_path / "submission_vector.json"
    predictions.write_text("{}")
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"w")
    weights.with_suffix(".json").write_text("{}")
    simulate = PredictConfig("simulate", simulate=noise_level(2, seed=5)).build_predictor()
    replay = PredictConfig("replay", predictions=FileRef.of(predictions), trust_pickle=True).build_predictor()
    network = PredictConfig("histrackmap", checkpoint=FileRef.of_checkpoint(weights), roi=ROI_100X50,
                            device="auto").build_predictor(threads=3)
    assert simulate == SimulatePredictor(noise_level(2, seed=5)) and simulate.needs_gt
    assert replay == ReplayPredictor(predictions.absolute(), trust_pickle=True) and not replay.needs_gt
    assert network == NetworkPredictor(weights.absolute(), roi=ROI_100X50, device="auto", threads=3)
    assert [p.name for p in (simulate, replay, network)] == ["simulate", "replay", "histrackmap"]
    assert all(isinstance(p, Predictor) for p in (simulate, replay, network))
    # what the stage asks of the config agrees with the predictor it builds
    assert PredictConfig("simulate", simulate=noise_level(0)).needs_gt == simulate.needs_gt


def test_outside_a_dask_worker_the_network_keeps_the_process_threads() -> None:
    assert predict._worker_threads() is None
