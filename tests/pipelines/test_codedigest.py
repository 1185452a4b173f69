"""Stage code digests from the stages' imports: what is in, what is out, and what changes a digest."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from pipelines import codedigest
from pipelines.codedigest import module_closure, stage_code_digest


def test_the_real_stages_cover_what_they_import():
    merge = set(module_closure("pipelines.stages.merge"))
    # the modules the old hand list left out, and the lazy imports of the compute function
    assert {"histrackmap.types", "histrackmap.fileio", "histrackmap.merge.geoparquet",
            "data_specs.global_map"} <= merge
    # the drawing is the render stage's code, not merge's
    assert "histrackmap.viz.global_map_png" not in merge
    assert {"histrackmap.viz.global_map_png", "histrackmap.viz.overlay", "histrackmap.viz.scene_view"} <= \
        set(module_closure("pipelines.stages.render"))
    # another stage's module is read for its readers only: not predict's model, not the extractors
    assert "pipelines.stages.predict" in merge and not any(m.startswith("histrackmap.model") for m in merge)
    assert "histrackmap.datasets.av2" not in merge and "histrackmap.tracking" not in merge
    # the runner is not stage code
    assert not merge & {"pipelines.cache", "pipelines.dag", "pipelines.executor", "pipelines.codedigest"}
    predict = set(module_closure("pipelines.stages.predict"))
    assert {"histrackmap.model.predictor", "histrackmap.predictors.replay", "histrackmap.tracking.tracker"} <= predict
    # a function-level import two modules down (metrics.scene -> metrics.track_ids)
    assert "histrackmap.metrics.track_ids" in module_closure("pipelines.stages.evaluate")
    extract = set(module_closure("pipelines.stages.extract"))
    assert {"histrackmap.datasets.av2_map", "histrackmap.datasets.nuscenes_map", "histrackmap.datasets.validate",
            "data_specs.splits"} <= extract
    with pytest.raises(ValueError, match="not a module"):
        module_closure("numpy")


@pytest.fixture
def fake_packages(tmp_path, monkeypatch):
    """A tiny histrackmap / pipelines / data_specs in tmp_path, in place of the real ones."""
    files = {
        "histrackmap/__init__.py": "",
        "histrackmap/used.py": "from . import helper\n",
        "histrackmap/helper.py": "X = 1\n",
        "histrackmap/unused.py": "Y = 1\n",
        "histrackmap/heavy.py": "Z = 1\n",
        "data_specs/__init__.py": "",
        "data_specs/lists/names.txt": "a\n",
        "pipelines/__init__.py": "",
        "pipelines/cache.py": "import histrackmap.unused\n",
        "pipelines/stages/__init__.py": "",
        "pipelines/stages/other.py": "import data_specs\n\ndef compute():\n    import histrackmap.heavy\n",
        "pipelines/stages/mine.py": textwrap.dedent("""\
            import pipelines.cache
            from pipelines.stages import other

            def compute():
                from histrackmap.used import helper
        """),
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    monkeypatch.setattr(codedigest, "_package_dir", lambda package: tmp_path / package)
    for cached in (codedigest._parse, codedigest.module_closure, codedigest.external_imports, codedigest.stage_code_digest):
        cached.cache_clear()
    yield tmp_path
    for cached in (codedigest._parse, codedigest.module_closure, codedigest.external_imports, codedigest.stage_code_digest):
        cached.cache_clear()


def _edit(root: Path, name: str, text: str) -> None:
    (root / name).write_text(text)
    codedigest._parse.cache_clear()
    codedigest.external_imports.cache_clear()
    codedigest.module_closure.cache_clear()
    codedigest.stage_code_digest.cache_clear()


def test_closure_follows_function_level_and_relative_imports_but_not_the_runner(fake_packages):
    assert module_closure("pipelines.stages.mine") == (
        "data_specs", "histrackmap", "histrackmap.helper", "histrackmap.used", "pipelines.stages.mine",
        "pipelines.stages.other")
    assert "histrackmap.heavy" in module_closure("pipelines.stages.mine", reader_rule=False)


@pytest.mark.parametrize("name, changes", [
    ("histrackmap/helper.py", True),  # imported inside a function, through a relative import
    ("data_specs/lists/names.txt", True),  # data shipped in an imported package
    ("pipelines/stages/other.py", True),  # the module of a stage it reads
    ("histrackmap/heavy.py", False),  # what the other stage's compute imports
    ("histrackmap/unused.py", False),  # imported by the runner only
    ("pipelines/cache.py", False),
])
def test_which_edits_change_the_digest(fake_packages, name, changes):
    before = stage_code_digest("pipelines.stages.mine")
    _edit(fake_packages, name, (fake_packages / name).read_text() + "# edited\n")
    assert (stage_code_digest("pipelines.stages.mine") != before) is changes


def test_the_shipped_networks_are_not_code(tmp_path):
    """Retraining the demo networks must not change the train stage's own key (nor predict's: a build
    knows a checkpoint by its digest): the weights folder is trained data, not package data."""
    assert "histrackmap.model" in module_closure("pipelines.stages.train")
    package = tmp_path / "model"
    for name in ("__init__.py", "weights/demo-nuscenes.safetensors", "tables/classes.txt"):
        (package / name).parent.mkdir(parents=True, exist_ok=True)
        (package / name).write_text("x")
    files = codedigest._data_files(package / "__init__.py", "histrackmap.model")
    assert files == [package / "tables" / "classes.txt"]  # data next to the code counts, the weights do not
