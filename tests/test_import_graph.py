"""The import graph of the package (read from the source with `ast`, lazy imports inside functions
included): no module imports one of a higher layer, two packages of one layer do not import each
other, and no modules import each other in a circle (issue 24: `stages/report.py` <->
`stages/city_report.py`, `city/publish.py` -> `viz/city_png.py` -> `city/` and the lazy
`cache` -> `toolchain` -> `registry` -> stages -> `cache` were such circles; the stages now hand the
store their toolchain).

The layers, lowest first (a package may import its own modules and those of lower layers):
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("histrackmap", "pipelines", "data_specs")
LAYERS: tuple[tuple[str, ...], ...] = (
    ("histrackmap.types", "histrackmap.fileio", "histrackmap"),  # "histrackmap": the package's own __init__
    ("data_specs",),
    ("histrackmap.geometry",),
    ("histrackmap.datasets", "histrackmap.merge", "histrackmap.tracking", "histrackmap.synthetic"),
    ("histrackmap.metrics",),  # G-mAP scores the merge's global maps
    ("histrackmap.predictors",),  # replay and simulate: datasets, metrics' and tracking's track ids
    ("histrackmap.model",),  # the network's predictor writes predictors' tables
    ("histrackmap.training",),  # trains the network: the network never imports its training
    ("histrackmap.city",),  # fuses merged maps, scores them with metrics
    ("histrackmap.viz",),  # draws scene and city maps
    ("pipelines",),  # stages, cache, graph: everything below
    ("pipelines.cli",),  # the commands: nothing but `python -m pipelines` imports them
    ("pipelines.__main__",),
)
ROOTS = frozenset({"histrackmap"})  # a group that names a package's __init__ only, not its subpackages


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (REPO_ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(REPO_ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module `name` refers to (a name inside a module resolves to the module)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imports_of(module: str) -> set[str]:
    """Project modules `module` imports anywhere in its source."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {t for a in node.names if (t := _resolve(a.name))}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            for alias in node.names:
                target = _resolve(f"{base}.{alias.name}")
                if target is None or target == module:
                    target = _resolve(base)
                if target:
                    found.add(target)
    found.discard(module)
    return found


GRAPH = {module: imports_of(module) for module in MODULES}


def group_of(module: str) -> tuple[int, str]:
    """(layer, group): the longest group prefix in LAYERS that names `module`."""
    best: tuple[int, str] | None = None
    for layer, groups in enumerate(LAYERS):
        for group in groups:
            named = module == group or (group not in ROOTS and module.startswith(group + "."))
            if named and (best is None or len(group) > len(best[1])):
                best = (layer, group)
    if best is None:
        raise AssertionError(f"{module} is in no layer of tests/test_import_graph.py: add it")
    return best


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    out.append(sorted(component))
    return out


def test_every_module_has_a_layer():
    assert len(MODULES) > 150
    for module in MODULES:
        group_of(module)


def test_no_import_runs_up_a_layer_or_across_one():
    wrong = []
    for module, targets in GRAPH.items():
        layer, group = group_of(module)
        for target in targets:
            target_layer, target_group = group_of(target)
            if target_layer > layer or (target_layer == layer and target_group != group):
                wrong.append(f"{module} ({group}) imports {target} ({target_group})")
    assert sorted(wrong) == []


def test_no_modules_import_each_other_in_a_circle():
    assert _cycles(GRAPH) == []


def test_the_reader_sees_lazy_relative_and_from_imports(tmp_path):
    """The graph reader itself, on the modules the old circles ran through."""
    assert "pipelines.stages.city_report" in GRAPH["pipelines.stages.report"]
    assert "pipelines.stages.report" not in GRAPH["pipelines.stages.city_report"]
    assert "histrackmap.viz.city_png" not in GRAPH["histrackmap.city.publish"]
    assert {"histrackmap.city.gt", "histrackmap.city.state"} <= GRAPH["histrackmap.viz.city_png"]
    assert "histrackmap.metrics.track_ids" in GRAPH["histrackmap.metrics.scene"]  # imported inside a function
    assert "pipelines.registry" not in GRAPH["pipelines.toolchain"] and "pipelines.toolchain" in GRAPH["pipelines.cache"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


@pytest.mark.parametrize("module, target", [("histrackmap.city.publish", "histrackmap.viz.city_png"),
                                            ("histrackmap.metrics.scene", "pipelines.cache"),
                                            ("data_specs.common", "histrackmap.geometry"),
                                            ("histrackmap.model.predictor", "histrackmap.training.data")])
def test_an_upward_import_would_be_found(module, target):
    layer, _ = group_of(module)
    assert group_of(target)[0] > layer


def test_the_readmes_layout_lists_the_packages_in_layer_order():
    """README's "Layout" table: every package of LAYERS, lowest layer first."""
    readme = (REPO_ROOT / "README.md").read_text()
    table = readme[readme.index("## Layout"):].split("\n## ")[0]
    paths = [cell.strip("`/") for row in table.splitlines() if row.startswith("| `")
             for cell in row.split("|")[1].strip().split(", ")]
    names = [p.removesuffix(".py").replace("/", ".") for p in paths]
    listed = [n for n in names if n.split(".")[0] in PACKAGES]
    expected = [group for groups in LAYERS for group in groups if group not in ROOTS and group != "pipelines.__main__"]
    assert sorted(listed) == sorted(expected)
    layers = [group_of(name)[0] for name in listed]
    assert layers == sorted(layers)
    assert {"docs", "tests", "benchmarks"} <= set(names)
