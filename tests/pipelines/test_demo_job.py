"""The default main job (`python -m pipelines build-global-maps` with no dataset arguments) and
`python -m pipelines train --ship`, through the CLI.

Both run on a small demo (the generator's default sizes take minutes: `_demo_key` is pointed at a
small `DemoConfig`, everything else is the command as a user runs it). The default job runs the
networks that ship in the package, one per camera rig; `train --ship` ships into a temporary
weights folder (`histrackmap.model.shipped.WEIGHTS_FOLDER` pointed there), never the package's.
Expected digests are computed here with hashlib from the files' bytes.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

import data_specs.scene_report
from histrackmap.model import shipped
from histrackmap.synthetic.demo import DemoConfig
from pipelines.cli import main
from pipelines.stages import demo_data

pytestmark = pytest.mark.slow
SMALL_DEMO = DemoConfig(nuscenes_train=1, nuscenes_val=1, nuscenes_keyframes=4, nuscenes_image_size=(160, 90),
                        av2_train=1, av2_val=1, av2_sweeps=12, av2_image_scale=0.05, world_grid=(3, 3))
RIGS = ("av2", "nuscenes")


@pytest.fixture(scope="module")
def small_demo(tmp_path_factory):
    """A cache folder holding the small demo; while the module runs, the CLI's demo is that one."""
    with pytest.MonkeyPatch.context() as patch:
        real = demo_data._demo_key
        patch.setattr(demo_data, "_demo_key", lambda seed, config: real(seed, SMALL_DEMO if config is None else config))
        yield tmp_path_factory.mktemp("demo-cache")


def checkpoint_digest(weights: Path) -> str:
    """sha256 of the weights' sha256 and the sidecar's, space separated (a checkpoint is both files)."""
    parts = [hashlib.sha256(path.read_bytes()).hexdigest() for path in (weights, weights.with_suffix(".json"))]
    return hashlib.sha256(" ".join(parts).encode()).hexdigest()


def predict_manifests(cache: Path, run: dict) -> dict[str, dict]:
    """The predict artifact's manifest of each scene of run.json, by dataset."""
    found = {}
    for scene in run["artifacts"]["scenes"]:
        key = scene["keys"]["predict"]
        found[scene["dataset"]] = json.loads((cache / "predict" / key[:2] / key / "manifest.json").read_text())
    return found


def build(cache: Path, out: Path, *extra: str) -> int:
    return main(["build-global-maps", "--cache", str(cache), "--out", str(out), "--scheduler", "sync",
                 "--no-progress", *extra])


def assert_ran_the_networks(cache: Path, out: Path, weights: dict[str, Path]) -> None:
    """Each rig's scenes were predicted by its own checkpoint, and the report names its digest."""
    expected = {rig: checkpoint_digest(path) for rig, path in weights.items()}
    assert len(set(expected.values())) == len(RIGS)  # two different networks
    run = json.loads((out / "run.json").read_text())
    # no scene failed; a city of empty maps (one-step networks) may: the city stage refuses them by design
    assert run["predictor"] == "histrackmap" and all(f["stage"] == "city" for f in run["failures"])
    rows = data_specs.scene_report.validate(out / "scene_report.parquet").to_pylist()
    assert sorted(r["dataset"] for r in rows) == sorted(RIGS)  # one val scene per rig
    for row in rows:
        assert row["predictor"] == "histrackmap" and row["error"] is None
        assert row["model_sha256"] == expected[row["dataset"]]
        assert row["mAP"] is not None and 0.0 <= row["mAP"] <= 1.0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["models"] == {rig: {"sha256": expected[rig]} for rig in RIGS}
    assert "histrackmap/model/weights/demo-<dataset>.safetensors" in summary["note"]
    for rig, manifest in predict_manifests(cache, run).items():  # predict_by_dataset: the rig's own network
        predict = manifest["config"]["config"] if "config" in manifest["config"] else manifest["config"]
        assert predict["predictor"] == "histrackmap", manifest["config"]
        assert predict["checkpoint"] == {"sha256": expected[rig]}, (rig, predict["checkpoint"])
        assert manifest["meta"]["device"] == "cpu" and manifest["meta"]["n_predictions"] > 0


def test_the_default_main_job_runs_the_shipped_network_of_each_camera_rig(small_demo, tmp_path):
    out = tmp_path / "out"
    assert build(small_demo, out) == 0
    assert_ran_the_networks(small_demo, out, {rig: shipped.WEIGHTS_FOLDER / f"demo-{rig}.safetensors" for rig in RIGS})
    assert sorted(p.name for p in (out / "global_maps").iterdir()) == sorted(
        f"{scene}.{ext}" for scene in (r["scene_id"] for r in data_specs.scene_report.validate(
            out / "scene_report.parquet").to_pylist()) for ext in ("parquet", "png"))


def test_train_ship_writes_both_rigs_networks_where_the_default_job_finds_them(small_demo, tmp_path, monkeypatch,
                                                                              capsys):
    package_folder = shipped.WEIGHTS_FOLDER
    package = {path.name: path.read_bytes() for path in package_folder.iterdir()}
    weights = tmp_path / "weights"
    weights.mkdir()
    monkeypatch.setattr(shipped, "WEIGHTS_FOLDER", weights)
    copies = tmp_path / "copies"
    argv = ["train", "--cache", str(small_demo), "--stage1-steps", "1", "--stage2-steps", "1", "--stage3-steps", "1",
            "--threads", "1",
            "--scheduler", "sync", "--no-progress", "--ship", "--out", str(copies)]
    assert main(argv) == 0
    for rig in RIGS:
        assert sorted(p.name for p in weights.glob(f"demo-{rig}.*")) == sorted(
            f"demo-{rig}.{ext}" for ext in ("json", "learning.json", "safetensors"))
        sidecar = json.loads((weights / f"demo-{rig}.json").read_text())
        assert sidecar["step"] == 1, sidecar["step"]  # the tiny schedule's last stage: 1 step
        assert (copies / f"{rig}.safetensors").read_bytes() == (weights / f"demo-{rig}.safetensors").read_bytes()
        assert json.loads((weights / f"demo-{rig}.learning.json").read_text())
    # a second run trains nothing (the train stage is cached) and ships the same bytes
    shipped_bytes = {p.name: p.read_bytes() for p in weights.iterdir()}
    for path in weights.iterdir():
        path.unlink()
    capsys.readouterr()
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert all(f"train {rig}: cached" in err for rig in RIGS), err[-2000:]
    assert {p.name: p.read_bytes() for p in weights.iterdir()} == shipped_bytes
    # the default job now runs the networks just shipped; the package's own were never touched
    out = tmp_path / "out"
    # networks of one step per stage draw empty maps, which the city stage refuses (its error is in the report,
    # exit 1, the outputs are written): what this checks is which networks predicted
    assert build(small_demo, out) in (0, 1)
    assert_ran_the_networks(small_demo, out, {rig: weights / f"demo-{rig}.safetensors" for rig in RIGS})
    assert {path.name: path.read_bytes() for path in package_folder.iterdir()} == package
