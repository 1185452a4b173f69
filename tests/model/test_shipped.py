"""The shipped demo networks are what their sidecars say: the demo schedule of this code, on the demo's
train scenes, and a re-run of their first training steps on regenerated demo data gives the losses
their sidecar recorded."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from histrackmap.model.checkpoint import load_checkpoint, sidecar_path
from histrackmap.model.shipped import demo_checkpoint
from histrackmap.synthetic.demo import DemoConfig, av2_log_ids, nuscenes_scene_names
from pipelines.training import demo_train_config

DATASETS = ("nuscenes", "av2")
MAX_BYTES = 10 * 1024 * 1024


def _sidecar(dataset: str) -> dict:
    return json.loads(sidecar_path(demo_checkpoint(dataset)).read_text())


@pytest.mark.parametrize("dataset", DATASETS)
def test_the_shipped_network_loads_and_its_sidecar_describes_the_demo_schedule(dataset: str) -> None:
    path = demo_checkpoint(dataset)
    model, info = load_checkpoint(path)  # refuses weights whose sha256 differs from the sidecar's
    size = path.stat().st_size + sidecar_path(path).stat().st_size
    assert size <= MAX_BYTES
    made_by = info.extra["made_by"]
    expected = demo_train_config(dataset)
    assert made_by["dataset"] == dataset and made_by["split"] == "train"
    from histrackmap.training.schedule import TrainConfig

    # compared as configs: a field added later with the default that trained them reads back as it
    assert [TrainConfig.from_json(stage) for stage in made_by["schedule"]] == list(expected.schedule)
    assert made_by["seed"] == expected.seed and made_by["threads"] == expected.threads
    demo = DemoConfig()
    scenes = (nuscenes_scene_names(0, demo.nuscenes_train, demo.nuscenes_val) if dataset == "nuscenes"
              else av2_log_ids(0, demo.av2_train, demo.av2_val))["train"]
    assert made_by["scenes"] == sorted(scenes)
    last_stage = expected.schedule[-1].stage
    assert info.extra["stage"] == last_stage and info.step == expected.schedule[-1].steps
    switches = ("use_class_embedding", "use_pv_prior", "use_bev_prior")  # set by the last stage
    assert dataclasses.replace(model.config, **{n: getattr(expected.model, n) for n in switches}) == expected.model
    assert info.extra["validation"], "the sidecar carries the validation curve"


def test_the_shipped_networks_were_made_by_this_code_of_the_train_stage() -> None:
    """The sidecar's code digest is the train stage's digest now: a change to the training code (the
    network, its losses, the loader, the data it reads) fails here until `make train-demo` re-ships."""
    from pipelines.codedigest import stage_code_digest
    from pipelines.stages import train

    now = stage_code_digest(train.__name__)
    for dataset in DATASETS:
        recorded = _sidecar(dataset)["extra"]["made_by"]["code"]
        assert recorded == now, (f"demo-{dataset}: trained by train-stage code {recorded[:12]}, this code is "
                                 f"{now[:12]}: `make train-demo` re-ships the networks")


@dataclasses.dataclass(frozen=True)
class Regenerated:
    """The demo's nuScenes train split, regenerated and extracted in a fresh cache."""

    root: Path
    pairs: list  # (extract, gt_tracks) ArtifactRefs per scene
    files: list  # (scene id, frames file, gt file), by scene id


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory: pytest.TempPathFactory) -> Regenerated:
    """Regenerate the demo data (seed 0) in a fresh cache, never a developer's, and extract its
    nuScenes train split through the DAG."""
    from pipelines.cache import ArtifactStore
    from pipelines.dag import RunPlan, run_plan
    from pipelines.executor import SyncExecutor
    from pipelines.stages.demo_data import demo_datasets, run_demo_data
    from pipelines.stages.extract import FRAMES_FILE
    from pipelines.stages.gt_tracks import GT_FILE
    from pipelines.training import scene_pairs

    store = ArtifactStore(tmp_path_factory.mktemp("demo-cache"))
    demo = run_demo_data(store, 0)
    assert demo.executed
    train_set = next(d for d in demo_datasets(demo, "train") if d.dataset == "nuscenes")
    pairs = scene_pairs(run_plan(RunPlan(datasets=(train_set,)), store, SyncExecutor(), progress=False))
    files = sorted(((e.meta["scene_id"], e.file(FRAMES_FILE), g.file(GT_FILE)) for e, g in pairs),
                   key=lambda entry: entry[0])
    return Regenerated(train_set.root_path, pairs, files)


@pytest.mark.slow
def test_the_regenerated_training_data_has_the_recorded_recipe(regenerated: Regenerated) -> None:
    """On any machine: the same scenes, made by the same generator, seed, sizes, extract and gt_tracks
    code and configs as the data the networks were trained on (`pipelines.provenance.data_recipe`)."""
    from pipelines.provenance import data_recipe

    made_by = _sidecar("nuscenes")["extra"]["made_by"]
    assert [name for name, _, _ in regenerated.files] == made_by["scenes"]
    assert data_recipe(regenerated.pairs, regenerated.root) == made_by["data_recipe"]


@pytest.mark.slow
def test_a_rerun_of_the_first_steps_reproduces_the_recorded_losses(regenerated: Regenerated,
                                                                   tmp_path: Path) -> None:
    """On a machine of the shipping machine's arithmetic (any BLAS kernel): the regenerated data has the
    recorded bytes, and the first steps of the schedule, run as the train stage runs them, give the
    recorded losses. Elsewhere the data's last bits differ (README "Which bits are reproducible where")."""
    from histrackmap.training.data import files_fingerprint
    from histrackmap.training.loader import SAMPLER_VERSION
    from pipelines.provenance import arithmetic_digest
    from pipelines.stages.train import probe_losses

    sidecar = _sidecar("nuscenes")
    made_by = sidecar["extra"]["made_by"]
    if made_by.get("sampler") != SAMPLER_VERSION:
        pytest.skip("the shipped networks were trained with another clip sampler (before the epoch sampler of "
                    "histrackmap.training.loader): `make train-demo` re-ships them")
    if arithmetic_digest() != made_by["arithmetic"]:
        pytest.skip("numpy's SIMD paths or libm differ from the shipping machine's (pipelines.provenance."
                    "arithmetic_digest): the data's bytes and the losses on them are not comparable here")
    assert files_fingerprint(regenerated.files) == sidecar["training_data_fingerprint"]
    losses = probe_losses(regenerated.files, regenerated.root, demo_train_config("nuscenes"), tmp_path)
    assert losses == pytest.approx(sidecar["extra"]["probe_losses"], rel=1e-4)
