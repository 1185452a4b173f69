"""The toolchain of a stage: the versions of what its output depends on beside our own code, which
enter its action key (`pipelines.cache.action_key`), as Bazel keys an action on its toolchain.

An upgrade of numpy, shapely or the GEOS it runs, pyarrow, opencv, torch, scipy, numba, av2 or the
nuScenes devkit then recomputes the artifacts of the stages that use it (and what reads them, by
their digests), and a rerun on the same install computes nothing.

Which libraries: those the stage's code imports, found as its code digest finds that code
(`pipelines.codedigest.external_imports`: the same import closure, read, not run), as installed
distributions (`importlib.metadata`), minus the standard library and `NOT_IN_OUTPUTS` (the
scheduler and the progress bar, which move artifacts but compute none of them); plus the Python
interpreter, and GEOS where shapely is one. The closure follows another stage's readers, so a
stage may list a library it only reads through: an upgrade then recomputes a little more than
needed, never less. (torch is the network's: `train` and `predict` list it; merge and what follows
read predict's output by its digest, so they recompute after a torch upgrade only where the
predictions changed.) Each stage hands the store its own
(`store.run(..., code=stage_code_digest(__name__), toolchain=stage_toolchain(__name__))`), so the
store needs no registry of stages; an action that names none (tests' ad-hoc stages) gets the
interpreter only.
"""

from __future__ import annotations

import platform
import sys
from functools import lru_cache
from importlib import metadata

from pipelines.codedigest import external_imports

NOT_IN_OUTPUTS = frozenset({"dask", "distributed", "tqdm", "tblib", "cloudpickle", "psutil"})
DISTRIBUTIONS: dict[str, tuple[str, ...]] = {
    "cv2": ("opencv-python-headless", "opencv-python", "opencv-contrib-python-headless", "opencv-contrib-python"),
    "PIL": ("pillow",),
    "nuscenes": ("nuscenes-devkit",),
    "yaml": ("PyYAML",),
    "sklearn": ("scikit-learn",),
}
"""Import name -> the distributions that install it, where the name differs (else the same name)."""


class ToolchainError(RuntimeError):
    """A library a stage imports is not an installed distribution we can name a version of."""


def python_version() -> str:
    return f"{platform.python_implementation()} {platform.python_version()}"


@lru_cache(maxsize=None)
def distribution_version(import_name: str) -> tuple[str, str] | None:
    """(distribution, version) of the distribution that installs `import_name`, or None if none does."""
    for distribution in DISTRIBUTIONS.get(import_name, (import_name,)):
        try:
            return distribution, metadata.version(distribution)
        except metadata.PackageNotFoundError:
            continue
    return None


def libraries_of(module: str) -> tuple[str, ...]:
    """Import names of the third-party libraries whose versions the key of `module`'s stage covers."""
    return tuple(sorted(name for name in external_imports(module)
                        if name not in sys.stdlib_module_names and name not in NOT_IN_OUTPUTS))


@lru_cache(maxsize=None)
def module_toolchain(module: str) -> tuple[tuple[str, str], ...]:
    """(what, version) pairs of the stage whose code is `module`: the interpreter, each library's
    distribution, and GEOS where shapely is one. A library imported but not installed as a
    distribution raises `ToolchainError` (its version is unknown, so the key could not change with it)."""
    found = [("python", python_version())]
    for name in libraries_of(module):
        located = distribution_version(name)
        if located is None:
            raise ToolchainError(f"{module} imports {name!r}, which no installed distribution provides "
                                 f"(name its distribution in pipelines.toolchain.DISTRIBUTIONS)")
        found.append(located)
        if name == "shapely":
            import shapely

            found.append(("GEOS", shapely.geos_version_string))
    return tuple(sorted(found))


def stage_toolchain(module: str) -> dict[str, str]:
    """The toolchain of the stage whose code is `module` (the stage passes its `__name__`, as it passes
    its code digest): what its action key covers."""
    return dict(module_toolchain(module))


def interpreter_toolchain() -> dict[str, str]:
    """The toolchain of an action that names none (tests' ad-hoc stages): the interpreter only."""
    return {"python": python_version()}
