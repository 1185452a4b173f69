"""The stage registry is the one list of stages: what `--force` recomputes, the command line's
choices, the scene report's key and seconds columns and the README's table all agree with it; and
the action key covers each stage's toolchain (a library's version changes the keys of the stages
whose code imports it, and only theirs)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

import data_specs.scene_report
from pipelines import registry, toolchain
from pipelines.cache import action_key
from pipelines.cli import build, extract, train
from pipelines.registry import Kind, downstream, forced_closure

REPO = Path(__file__).resolve().parents[2]
SCENE_STAGES = ("extract", "gt_tracks", "predict", "merge", "evaluate", "render", "gap")


def test_every_stage_is_declared_once_upstream_first_with_the_kind_it_runs_as():
    assert registry.names() == ("demo_data", "index", "extract", "gt_tracks", "train", "predict", "merge", "evaluate",
                                "render", "gap", "city_fold", "city", "report")
    assert registry.names(Kind.SCENE) == SCENE_STAGES
    assert registry.names(Kind.LOCATION) == ("city_fold", "city")
    assert registry.names(Kind.RUN) == ("demo_data", "index", "train", "report")
    for stage in registry.STAGES:  # name and version are the module's own
        module = __import__(stage.module, fromlist=["NAME"])
        if stage.name == "city_fold":
            assert (module.FOLD, module.FOLD_VERSION) == (stage.name, stage.version)
        else:
            assert (module.NAME, module.VERSION) == (stage.name, stage.version)


def test_force_recomputes_what_reads_the_stage_directly_or_not():
    """Worked out by hand from the README's table (inputs, and the stages used outside the graph)."""
    assert downstream("report") == frozenset()
    assert downstream("city") == {"report"}
    assert downstream("city_fold") == {"city", "report"}
    assert downstream("gap") == {"city_fold", "city", "report"}
    assert downstream("render") == {"report"}
    assert downstream("evaluate") == {"render", "report"}
    assert downstream("merge") == {"evaluate", "render", "gap", "city_fold", "city", "report"}
    assert downstream("train") == downstream("predict") | {"predict"}
    assert downstream("gt_tracks") == {"train", "predict", "merge", "evaluate", "render", "gap", "city_fold", "city",
                                       "report"}
    assert downstream("index") == set(registry.names()) - {"demo_data", "index"}
    assert downstream("demo_data") == set(registry.names()) - {"demo_data"}
    assert forced_closure({"gap", "render"}) == {"gap", "render", "city_fold", "city", "report"}
    with pytest.raises(ValueError, match="unknown stage.*nope"):
        forced_closure({"nope"})


def test_a_declaration_that_depends_on_a_later_stage_is_refused():
    late = registry.Stage("late", 1, Kind.SCENE, "m", None, inputs=("later",), files=(), readers=(), what="")
    with pytest.raises(ValueError, match="late depends on later, declared after it"):
        registry._check(registry.STAGES + (late,))
    with pytest.raises(ValueError, match="declared twice"):
        registry._check(registry.STAGES + (registry.STAGES[-1],))
    with pytest.raises(ValueError, match="depends on itself"):
        registry.Stage("x", 1, Kind.SCENE, "m", None, inputs=("x",), files=(), readers=(), what="")


@pytest.mark.parametrize("command", [build, extract, train])
def test_every_command_takes_force_of_every_stage(command):
    sub = command.add_parser(argparse.ArgumentParser().add_subparsers())
    (force,) = [action for action in sub._actions if "--force" in action.option_strings]
    assert tuple(force.choices) == registry.names()
    assert all(stage in force.choices for stage in registry.names()) and "nope" not in force.choices
    shown = " ".join(sub.format_help().split())
    assert ", ".join(registry.names()) in shown
    for action in sub._actions:  # the command's other required options are not what this test reads
        action.required = False
    with pytest.raises(SystemExit):
        sub.parse_known_args(["--force", "nope"])
    assert sub.parse_known_args(["--force", "gap", "city_fold", "city"])[0].force == ["gap", "city_fold", "city"]


def test_scene_report_key_and_seconds_columns_are_the_registry_s():
    assert data_specs.scene_report.KEY_COLUMNS == tuple(f"key_{s}" for s in registry.report_key_stages())
    assert data_specs.scene_report.SECONDS_COLUMNS == tuple(f"seconds_{s}" for s in registry.report_seconds_stages())


def test_the_readme_s_stage_table_is_the_registry_s():
    assert registry.stage_table() in (REPO / "README.md").read_text()


def test_each_stage_s_toolchain_names_what_its_code_imports():
    found = {stage.name: toolchain.stage_toolchain(stage.module) for stage in registry.STAGES}
    assert all(t["python"].split()[1].count(".") == 2 for t in found.values())
    assert {"nuscenes-devkit", "av2", "numpy", "pyarrow", "shapely", "GEOS"} <= set(found["extract"])
    assert "torch" not in found["extract"] and "torch" not in found["gt_tracks"]  # the network is not theirs
    assert {"torch", "safetensors", "numpy"} <= set(found["train"]) and "torch" in found["predict"]
    assert {"shapely", "GEOS"} <= set(found["merge"]) and "opencv-python-headless" in found["render"]
    assert not any({"dask", "distributed", "tqdm"} & set(t) for t in found.values())  # they move, not make, outputs
    assert toolchain.interpreter_toolchain() == {"python": toolchain.python_version()}


def _keys(stages: tuple[str, ...] = registry.names()) -> dict[str, str]:
    toolchain.module_toolchain.cache_clear()
    return {stage: action_key(stage, 1, {"x": 1}, {}, toolchain=toolchain.stage_toolchain(registry.stage(stage).module))
            for stage in stages}


@pytest.fixture
def versions(monkeypatch):
    """`set(distribution, version)`: what importlib.metadata reports for it from now on."""
    from importlib import metadata

    real = metadata.version
    fake: dict[str, str] = {}
    monkeypatch.setattr(toolchain.metadata, "version", lambda name: fake.get(name) or real(name))
    yield fake.__setitem__
    toolchain.distribution_version.cache_clear()
    toolchain.module_toolchain.cache_clear()


@pytest.mark.parametrize("distribution, changed", [
    ("torch", {"train", "predict"}),  # the network's; the stages after predict read its output by digest
    ("nuscenes-devkit", {"demo_data", "index", "extract", "gap", "city_fold", "city", "report"}),  # gap: the map API (GlobalMapNet GT)
    ("shapely", set(registry.names())),
])
def test_a_library_version_changes_the_keys_of_the_stages_that_import_it_and_no_other(versions, distribution,
                                                                                         changed):
    before = _keys()
    assert _keys() == before  # the same install: the same keys
    toolchain.distribution_version.cache_clear()
    versions(distribution, "999.0")
    after = _keys()
    assert {stage for stage in before if before[stage] != after[stage]} == changed


def test_geos_and_python_enter_the_key(monkeypatch):
    import shapely

    before = _keys(("merge", "extract"))
    monkeypatch.setattr(shapely, "geos_version_string", "9.9.9")
    assert _keys(("merge", "extract")) != before
    monkeypatch.undo()
    assert _keys(("merge", "extract")) == before
    monkeypatch.setattr(toolchain.platform, "python_version", lambda: "3.99.0")
    assert _keys(("merge",))["merge"] != before["merge"]
    monkeypatch.undo()
    toolchain.module_toolchain.cache_clear()


def test_an_imported_library_without_a_distribution_is_an_error_not_a_silent_gap(monkeypatch):
    toolchain.module_toolchain.cache_clear()
    monkeypatch.setattr(toolchain, "libraries_of", lambda module: ("numpy", "no_such_library_h24a"))
    with pytest.raises(toolchain.ToolchainError, match="imports 'no_such_library_h24a'"):
        toolchain.module_toolchain("pipelines.stages.merge")
    toolchain.module_toolchain.cache_clear()
