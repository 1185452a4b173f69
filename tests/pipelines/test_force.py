"""`--force STAGE` through the command line on the demo data, a stage of each kind (per scene: gap;
per location: city_fold, city; per run: report), each recomputing what the README's stage table
says it does and nothing else; and a warm rerun that computes nothing.

What a run computed is counted from the cache, not from the run's own summary: every manifest it
published carries its run id (a forced artifact is replaced in place, so it carries the new one).
A small demo (`_demo_key` pointed at a small `DemoConfig`, as in test_demo_job) with the simulator
as predictor: 2 nuScenes val scenes in boston-seaport, 1 AV2 val log in WDC, so 3 scenes, 3 fold
steps and 2 cities.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from histrackmap.synthetic.demo import DemoConfig
from pipelines.cli import main
from pipelines.stages import demo_data

pytestmark = pytest.mark.slow
SMALL_DEMO = DemoConfig(nuscenes_train=1, nuscenes_val=2, nuscenes_keyframes=4, nuscenes_image_size=(160, 90),
                        av2_train=1, av2_val=1, av2_sweeps=12, av2_image_scale=0.05, world_grid=(3, 3))
N_SCENES, N_CITIES = 3, 2


def build(cache: Path, out: Path, *extra: str) -> int:
    return main(["build-global-maps", "--predictor", "simulate", "--cache", str(cache), "--out", str(out),
                 "--scheduler", "sync", "--no-progress", *extra])


def keys(out: Path) -> dict:
    """The artifact keys run.json names (without the scenes' seconds: timings)."""
    artifacts = json.loads((out / "run.json").read_text())["artifacts"]
    return artifacts | {"scenes": [{k: v for k, v in s.items() if k != "seconds"} for s in artifacts["scenes"]]}


def computed(cache: Path, out: Path) -> Counter[str]:
    """Artifacts per stage that the run of `out` published (by the run id in their manifests)."""
    run_id = json.loads((out / "run.json").read_text())["run_id"]
    counts: Counter[str] = Counter()
    for manifest in cache.glob("*/??/[!.]*/manifest.json"):
        if json.loads(manifest.read_text()).get("run_id") == run_id:
            counts[manifest.parts[-4]] += 1
    return counts


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """(cache, out) of one cold build of the small demo; the CLI's demo is that one while the module runs."""
    with pytest.MonkeyPatch.context() as patch:
        real = demo_data._demo_key
        patch.setattr(demo_data, "_demo_key", lambda seed, config: real(seed, SMALL_DEMO if config is None else config))
        base = tmp_path_factory.mktemp("force")
        cache, out = base / "cache", base / "out"
        assert build(cache, out) == 0
        cold = computed(cache, out)
        assert cold == {"demo_data": 1, "index": 2, **{s: N_SCENES for s in ("extract", "gt_tracks", "predict", "merge",
                        "evaluate", "render", "gap", "city_fold")}, "city": N_CITIES, "report": 1}, cold
        yield cache, out


def test_every_artifact_holds_the_files_its_stage_declares_and_no_other(demo):
    from pipelines import registry

    cache, _ = demo
    seen: dict[str, set[str]] = {}
    for manifest in cache.glob("*/??/[!.]*/manifest.json"):
        document = json.loads(manifest.read_text())
        declared = registry.stage(document["stage"]).files
        for name in document["outputs"]:
            assert name in declared or any(d.endswith("/") and name.startswith(d) for d in declared), \
                (document["stage"], name)
        seen.setdefault(document["stage"], set()).update(document["outputs"])
    assert set(seen) == set(registry.names()) - {"train"}  # a build trains nothing


def test_a_warm_rerun_computes_nothing(demo):
    cache, out = demo
    before = keys(out)
    assert build(cache, out) == 0
    assert computed(cache, out) == {} and json.loads((out / "run.json").read_text())["executed"] == 0
    assert keys(out) == before  # the same keys: the same install, the same toolchain


@pytest.mark.parametrize("stage, expected", [
    ("gap", {"gap": N_SCENES, "city_fold": N_SCENES, "city": N_CITIES, "report": 1}),  # per scene
    ("city_fold", {"city_fold": N_SCENES, "city": N_CITIES, "report": 1}),  # per location: every fold step
    ("city", {"city": N_CITIES, "report": 1}),  # per location: the score only, the fold steps kept
    ("report", {"report": 1}),  # per run
])
def test_force_recomputes_the_stage_and_what_reads_it(demo, stage, expected):
    cache, out = demo
    before, before_keys = json.loads((out / "run.json").read_text()), keys(out)
    assert build(cache, out, "--force", stage) == 0
    assert computed(cache, out) == expected
    after = json.loads((out / "run.json").read_text())
    assert after["executed_by_stage"] == expected  # the finish line counts the same (the fold steps too)
    assert keys(out) == before_keys  # recomputed to the same keys, and the same files (but the reports' seconds)
    assert {n: e["sha256"] for n, e in after["files"].items() if n not in ("scene_report.parquet", "city_report.parquet")} \
        == {n: e["sha256"] for n, e in before["files"].items() if n not in ("scene_report.parquet", "city_report.parquet")}


@pytest.fixture
def torch_upgraded(monkeypatch):
    """importlib.metadata says torch is 999.0 (as after an upgrade) until the test ends."""
    from pipelines import toolchain

    real = toolchain.metadata.version
    monkeypatch.setattr(toolchain.metadata, "version", lambda name: "999.0" if name == "torch" else real(name))
    toolchain.distribution_version.cache_clear()
    toolchain.module_toolchain.cache_clear()
    yield
    toolchain.distribution_version.cache_clear()
    toolchain.module_toolchain.cache_clear()


def test_a_library_upgrade_recomputes_what_the_stages_that_import_it_made_and_a_rerun_nothing(demo, torch_upgraded,
                                                                                              tmp_path):
    """torch enters the keys of the stages whose code imports it (predict: the network's predictor);
    extract, gt_tracks, index and the demo data import no torch, so they are hits, and so are the stages
    after predict: the simulator's predictions are the same files, so their digests and the keys
    of what reads them are too."""
    cache, _ = demo
    out = tmp_path / "out"
    assert build(cache, out) == 0
    assert computed(cache, out) == {"predict": N_SCENES}
    assert build(cache, out) == 0
    assert computed(cache, out) == {}  # the upgraded install's own warm rerun
