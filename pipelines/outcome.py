"""What a graph value means: an artifact, or a failure (a raised exception: the task could not run at all).

Shared by the DAG (`pipelines.dag`) and the progress lines (`pipelines.progress`), which import
this module and not each other. Worker addresses in a failure's message (a worker that died, a
task killed on several workers) are written `<worker>`: a report never depends on which worker ran
a task, nor carries a host's address.
"""

from __future__ import annotations

import re
import traceback
from typing import Any

from pipelines.cache import ArtifactRef, StoreWriteError
from pipelines.stages.common import SceneRecord, StageFailure, describe_error

_WORKER_ADDRESS_RE = re.compile(r"\b(?:tcp|tls|ucx|inproc|ws|wss)://[^\s'\",)>\]]+")


def without_worker_addresses(text: str) -> str:
    """`text` with every Dask worker / scheduler address written `<worker>`."""
    return _WORKER_ADDRESS_RE.sub("<worker>", text)


def as_outcome(value: Any, scene: SceneRecord | None, stage: str) -> ArtifactRef | StageFailure:
    """A graph value as a ref or a failure (a raised exception: the task could not run at all)."""
    if isinstance(value, (ArtifactRef, StageFailure)):
        return value
    scene_id = scene.scene_id if scene is not None else "*"
    if isinstance(value, BaseException):
        return StageFailure(scene_id=scene_id, stage=stage, message=without_worker_addresses(describe_error(value)),
                            detail=without_worker_addresses("".join(traceback.format_exception(value))),
                            store_write=isinstance(value, StoreWriteError))
    return StageFailure(scene_id=scene_id, stage=stage, message=f"the task returned no result ({value!r})")


def run_counts(result: Any) -> dict[str, int]:
    """A finished run's (pipelines.dag.RunResult) scenes and cities, each counted apart: a failed city
    (its StageFailure names `<dataset>-<location>`) is not a failed scene, nor is a failed report.
    Keys: n_scenes, n_scenes_done, n_scenes_failed, n_cities, n_cities_done, n_cities_failed,
    n_other_failed (the report), n_failures (every failure, all kinds)."""
    scenes_failed = sum(1 for scene in result.scenes if scene.failure is not None)
    cities_failed = sum(1 for failure in result.failures if failure.stage == "city")
    scene_failures = {id(scene.failure) for scene in result.scenes if scene.failure is not None}
    others = sum(1 for f in result.failures if f.stage != "city" and id(f) not in scene_failures)
    n_cities = len(result.cities) + cities_failed
    return {"n_scenes": len(result.scenes), "n_scenes_done": len(result.scenes) - scenes_failed,
            "n_scenes_failed": scenes_failed, "n_cities": n_cities, "n_cities_done": len(result.cities),
            "n_cities_failed": cities_failed, "n_other_failed": others, "n_failures": len(result.failures)}


__all__ = ["as_outcome", "run_counts", "without_worker_addresses"]
