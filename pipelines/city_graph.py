"""The run graph's city part: one task per (dataset, location), after its scenes' stages.

A location's task gets, per scene (index order), the values of its `extract`, `gap` and `merge`
tasks; it orders the scenes by time itself (pipelines.stages.city.CityTask)."""

from __future__ import annotations

from typing import Any

from pipelines.cache import ArtifactStore
from pipelines.stages.common import SceneRecord


def task_key(stage: str, scene: SceneRecord, run: str = "") -> str:
    """`stage|dataset|scene`, then `|run` (the run's id): Dask shares a result between graphs by key
    name, so two runs on one client (other configs, other stores) never meet."""
    return f"{stage}|{scene.dataset}|{scene.scene_id}" + (f"|{run}" if run else "")


def city_input_stages() -> tuple[str, ...]:
    """What a location's task takes of each of its scenes: the city_fold stage's inputs (pipelines.registry)."""
    from pipelines.registry import stage

    return stage("city_fold").inputs


def city_key(dataset: str, location: str, run: str = "") -> str:
    return f"city|{dataset}|{location}" + (f"|{run}" if run else "")


def city_groups(scenes: list[SceneRecord]) -> dict[tuple[str, str], list[SceneRecord]]:
    """The run's scenes by (dataset, location), in index order (a scene without a location: none)."""
    groups: dict[tuple[str, str], list[SceneRecord]] = {}
    for scene in scenes:
        if scene.location:
            groups.setdefault((scene.dataset, scene.location), []).append(scene)
    return groups


def add_city_tasks(graph: dict[str, Any], plan: Any, store: ArtifactStore, scenes: list[SceneRecord],
                   run: str = "") -> list[str]:
    """One `CityTask` per location of the run into `graph` (after its scenes' extract, gap, merge); their keys
    (ending in `run`, as the scenes' task keys)."""
    from pipelines.guard import GuardedTask, Upstream
    from pipelines.stages.city import CityTask

    forced = plan.forced
    inputs = city_input_stages()
    keys = []
    for (dataset, location), members in city_groups(scenes).items():
        task = CityTask(store=store, dataset=dataset, location=location, scene_ids=tuple(s.scene_id for s in members),
                        config=plan.city, force_fold="city_fold" in forced, force_score="city" in forced)
        key = city_key(dataset, location, run)
        graph[key] = (GuardedTask("city", task.scene_id, task.run, Upstream.AS_DATA),
                      *[task_key(stage, scene, run) for scene in members for stage in inputs])
        keys.append(key)
    return keys
