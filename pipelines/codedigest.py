"""Which project code a stage runs, derived from its imports, and the digest of that code.

A stage's action key covers a digest of its code, so that a code change can never leave a stale
artifact behind. Instead of a hand-written list per stage (which goes stale as soon as a stage
calls something new), the code is found by reading the import statements, never by running them:
starting at the stage's module, every `import` and `from ... import` (at module level or inside a
function) of a module of `histrackmap`, `pipelines` or `data_specs` is followed, transitively,
with the parent packages each import runs. The digest is the sha256 over those modules' sources,
plus the data files shipped inside their packages (folders without `__init__.py`, such as
`data_specs/splits/`).

Two rules keep the digest to the code that makes the stage's output:

- The runner (`RUNNER_MODULES`: the store, the DAG, the executor, the CLI, ...) is not stage code:
  it moves artifacts around but does not compute them; the store's own format is versioned by
  `pipelines.cache.STORE_FORMAT`.
- A stage imports another stage's module to read that stage's artifact. From such a module only
  what runs on import is followed (module-level imports, transitively: the readers' code); the
  imports inside its compute function are that stage's code, and what it produced is already in
  the key through the input's digest.
"""

from __future__ import annotations

import ast
import hashlib
from functools import lru_cache
from importlib import util as import_util
from pathlib import Path

PACKAGES = ("histrackmap", "pipelines", "data_specs")
STAGES_PACKAGE = "pipelines.stages"
SHARED_STAGE_MODULES = frozenset({"pipelines.stages.common"})  # records every stage uses: followed in full
TRAINED_DATA = frozenset({"histrackmap.model.weights"})
"""Package data that is a stage's output, not code: the shipped demo networks are what the `train`
stage makes (counting them would change its own key with every training), and a build knows a
checkpoint by its digest in the predict config."""
RUNNER_MODULES = frozenset({
    "pipelines", "pipelines.__main__", "pipelines.cache", "pipelines.checkenv", "pipelines.cli",
    "pipelines.codedigest", "pipelines.dag", "pipelines.executor", "pipelines.outputs", "pipelines.progress",
    "pipelines.registry", "pipelines.toolchain",  # which stages there are and what their keys cover
    STAGES_PACKAGE,
})


@lru_cache(maxsize=None)
def _package_dir(package: str) -> Path | None:
    spec = import_util.find_spec(package)
    if spec is None or spec.origin is None:
        return None
    return Path(spec.origin).parent


def module_file(name: str) -> Path | None:
    """The source file of a project module (a package's `__init__.py`), or None if it is not one."""
    top, *rest = name.split(".")
    if top not in PACKAGES:
        return None
    base = _package_dir(top)
    if base is None:
        return None
    folder = base.joinpath(*rest)
    if (folder / "__init__.py").is_file():
        return folder / "__init__.py"
    candidate = folder.with_suffix(".py")
    return candidate if rest and candidate.is_file() else None


def _imports(name: str) -> tuple[frozenset[str], frozenset[str]]:
    """(module-level imports, all imports) of a project module, as project module names.
    Module level: what runs on import (class bodies included, function bodies not)."""
    top_level, everything, _ = _parse(name)
    return top_level, everything


@lru_cache(maxsize=None)
def _parse(name: str) -> tuple[frozenset[str], frozenset[str], frozenset[str]]:
    """`_imports`, and the top-level names of the modules outside the project that it imports
    (anywhere in the module; the standard library's too)."""
    path = module_file(name)
    if path is None:
        return frozenset(), frozenset(), frozenset()
    tree = ast.parse(path.read_bytes(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    top_level: set[str] = set()
    everything: set[str] = set()
    external: set[str] = set()

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if _is_type_checking_block(child):  # imports for the type checker never run
                for branch in child.orelse:  # type: ignore[attr-defined]
                    visit(ast.Module(body=[branch], type_ignores=[]), in_function)
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                targets = _targets(child, package)
                everything.update(targets)
                if not in_function:
                    top_level.update(targets)
                external.update(_external(child))
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(tree, False)
    return (frozenset(n for n in top_level if module_file(n) is not None),
            frozenset(n for n in everything if module_file(n) is not None),
            frozenset(external))


def _external(node: ast.Import | ast.ImportFrom) -> set[str]:
    if isinstance(node, ast.Import):
        tops = {alias.name.partition(".")[0] for alias in node.names}
    else:
        tops = set() if node.level or not node.module else {node.module.partition(".")[0]}
    return {top for top in tops if top not in PACKAGES and top != "__future__"}


@lru_cache(maxsize=None)
def external_imports(root: str) -> frozenset[str]:
    """Top-level names of the modules outside the project (standard library included) that the code
    of `module_closure(root)` imports: the libraries a stage's output may depend on."""
    return frozenset().union(*(_parse(name)[2] for name in module_closure(root)))


def _is_type_checking_block(node: ast.AST) -> bool:
    """`if TYPE_CHECKING:` (or `typing.TYPE_CHECKING`): its body runs only under a type checker."""
    if not isinstance(node, ast.If):
        return False
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _targets(node: ast.AST, package: str) -> set[str]:
    """Module names one import statement loads: the module, its parent packages, and imported
    names that are themselves modules (`from pkg import submodule`)."""
    names: set[str] = set()
    if isinstance(node, ast.Import):
        for alias in node.names:
            names |= _with_parents(alias.name)
    elif isinstance(node, ast.ImportFrom):
        if node.level:
            parts = package.split(".")
            base = ".".join(parts[: len(parts) - node.level + 1])
            module = f"{base}.{node.module}" if node.module else base
        else:
            module = node.module or ""
        names |= _with_parents(module)
        for alias in node.names:
            names.add(f"{module}.{alias.name}")  # kept only if it is a module
    return names


def _with_parents(name: str) -> set[str]:
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts) + 1)}


@lru_cache(maxsize=None)
def module_closure(root: str, *, reader_rule: bool = True) -> tuple[str, ...]:
    """Sorted project modules the module `root` runs, by the rules of the module docstring.
    `reader_rule=False` follows every import of every module (all a worker may import)."""
    if module_file(root) is None:
        raise ValueError(f"{root!r} is not a module of {', '.join(PACKAGES)}")
    full: set[str] = set()  # every import followed
    import_time: set[str] = set()  # module-level imports followed (reached through another stage's module)
    pending = [(root, True)]
    while pending:
        name, follow_all = pending.pop()
        if name in full or (not follow_all and name in import_time):
            continue
        (full if follow_all else import_time).add(name)
        if reader_rule and name in RUNNER_MODULES and name != root:
            continue  # not stage code, nor what it imports through it
        top_level, everything = _imports(name)
        if follow_all and reader_rule and name != root and name.startswith(f"{STAGES_PACKAGE}.") \
                and name not in SHARED_STAGE_MODULES:
            follow_all = False  # another stage's module: its readers' imports only
        pending.extend((child, follow_all) for child in sorted(everything if follow_all else top_level))
    seen = full | import_time
    if reader_rule:
        seen = {name for name in seen if name not in RUNNER_MODULES or name == root}
    return tuple(sorted(seen))


def _data_files(package_init: Path, package: str) -> list[Path]:
    """Files in the folders of a package that are not packages themselves (shipped data), but for
    `TRAINED_DATA`."""
    out: list[Path] = []
    for folder in sorted(p for p in package_init.parent.iterdir() if p.is_dir()):
        if (folder / "__init__.py").exists() or folder.name == "__pycache__" or f"{package}.{folder.name}" in TRAINED_DATA:
            continue
        out.extend(sorted(p for p in folder.rglob("*") if p.is_file() and "__pycache__" not in p.parts))
    return out


@lru_cache(maxsize=None)
def stage_code_digest(module: str) -> str:
    """sha256 over the sources (and package data) of `module_closure(module)`."""
    digest = hashlib.sha256()
    for name in module_closure(module):
        path = module_file(name)
        if path is None:  # module_closure keeps project modules only
            continue
        files = [path] + (_data_files(path, name) if path.name == "__init__.py" else [])
        for file in files:
            digest.update(f"{name}:{file.relative_to(path.parent).as_posix()}:".encode())
            digest.update(hashlib.sha256(file.read_bytes()).digest())
    return digest.hexdigest()
