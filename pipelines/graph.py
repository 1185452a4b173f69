"""The run's Dask graph: one task per (scene, stage), one city task per (dataset, location), a
report task over all of them, each a `GuardedTask` (pipelines.guard); and `resolve_cached`, which
finds in this process the tasks whose artifacts the store already holds.

Which stages run per scene and what each takes comes from the stage registry (pipelines.registry:
a stage's `inputs`, in the order its run function takes them); the runs themselves, with their
configs from the plan, are wired in `scene_runs`.

Task keys are `stage|dataset|scene|run` (`city|dataset|location|run`: `pipelines.city_graph`,
`report|run`): Dask shares a result between graphs by key name, so the run's id in every key keeps
two runs on one client (other configs, other stores) from ever receiving each other's results.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

from pipelines.cache import ArtifactRef, ArtifactStore, action_key
from pipelines.city_graph import add_city_tasks, city_groups, city_key, task_key  # noqa: F401 - dag reads them here
from pipelines.guard import GuardedTask, Upstream
from pipelines.plan import RunPlan
from pipelines.registry import report_key_stages
from pipelines.registry import stage as registered
from pipelines.stages.common import DatasetRef, SceneRecord
from pipelines.stages.evaluate import run_evaluate
from pipelines.stages.extract import run_extract
from pipelines.stages.gt_tracks import run_gt_tracks
from pipelines.stages.merge import run_merge
from pipelines.stages.predict import PredictConfig, run_predict
from pipelines.stages.render import run_render


def scene_runs(plan: RunPlan, store: ArtifactStore, dataset: DatasetRef, scene: SceneRecord) -> dict[
        str, tuple[Callable[..., ArtifactRef], tuple[str, ...]]]:
    """Per scene stage of the plan: its run (config and `--force` bound) and the stages whose task
    values it takes (the registry's inputs; predict without GT takes only the extract)."""
    forced = plan.forced
    runs: dict[str, Callable[..., ArtifactRef]] = {
        "extract": partial(run_extract, store, dataset, scene, plan.extract, force="extract" in forced)}
    inputs: dict[str, tuple[str, ...]] = {}
    if plan.track_gt:
        runs["gt_tracks"] = partial(run_gt_tracks, store, config=plan.gt_tracks_config, force="gt_tracks" in forced)
    predict = plan.predict_for(scene.dataset)
    if plan.track_gt and predict is not None:
        if predict.needs_gt:
            runs["predict"] = partial(run_predict, store, config=predict, dataset=dataset, force="predict" in forced)
        else:
            runs["predict"] = partial(_predict_without_gt, store, config=predict, dataset=dataset,
                                      force="predict" in forced)
            inputs["predict"] = ("extract",)
        runs["merge"] = partial(run_merge, store, config=plan.merge, force="merge" in forced)
        runs["evaluate"] = partial(run_evaluate, store, config=plan.evaluate, force="evaluate" in forced)
        runs["render"] = partial(run_render, store, config=plan.render, force="render" in forced)
        if plan.city is not None:
            from pipelines.stages.gap import GapConfig, run_gap

            runs["gap"] = partial(run_gap, store, config=GapConfig(roi=plan.city.city.roi), dataset=dataset, scene=scene,
                                  force="gap" in forced)
    return {stage: (runs[stage], inputs.get(stage, registered(stage).inputs)) for stage in plan.scene_stages
            if stage in runs}


def build_graph(plan: RunPlan, store: ArtifactStore, scenes: list[SceneRecord], run: str = "") -> tuple[
        dict[str, Any], dict[str, tuple[SceneRecord, str]]]:
    """The graph dict and, per key, which (scene, stage) it is; keys end in `run` (`task_key`). The
    report key is "report|run"."""
    by_dataset = {d.dataset: d for d in plan.datasets}
    graph: dict[str, Any] = {}
    labels: dict[str, tuple[SceneRecord, str]] = {}
    for scene in scenes:
        for stage, (task, inputs) in scene_runs(plan, store, by_dataset[scene.dataset], scene).items():
            key = task_key(stage, scene, run)
            graph[key] = (GuardedTask(stage, scene.scene_id, task), *[task_key(name, scene, run) for name in inputs])
            labels[key] = (scene, stage)
    cities = add_city_tasks(graph, plan, store, scenes, run) if plan.city is not None else []
    if plan.report is not None:
        from pipelines.stages.report import ReportTask

        roots = tuple((d.dataset, d.root) for d in plan.datasets)
        task = ReportTask(store=store, scenes=tuple(scenes), stages=plan.scene_stages, config=plan.report, roots=roots,
                          force="report" in plan.forced, key_stages=report_key_stages())
        graph[report_key(run)] = (
            GuardedTask("report", "*", task.run, Upstream.AS_DATA),
            [[task_key(stage, scene, run) for stage in plan.scene_stages] for scene in scenes], cities)
    return graph, labels


def report_key(run: str = "") -> str:
    return "report" + (f"|{run}" if run else "")


def _predict_without_gt(store: ArtifactStore, extracted: ArtifactRef, *, config: PredictConfig,
                        dataset: DatasetRef, force: bool) -> ArtifactRef:
    return run_predict(store, extracted, None, config, dataset=dataset, force=force)


class _Miss(Exception):
    """The probe store has no valid artifact for a task (or must not use one: forced)."""


class _ProbeStore(ArtifactStore):
    """The store, read only: `run` returns the valid artifact of the action or raises `_Miss`."""

    def run(self, stage: str, version: int, *, config: Any, compute: Any, inputs: Any = None,  # noqa: ARG002
            fingerprint: Any = None, code: str | None = None, toolchain: Mapping[str, str] | None = None,
            force: bool = False, exclusive: bool = False) -> ArtifactRef:
        if force:
            raise _Miss(stage)
        ref = self.lookup(stage, action_key(stage, version, config, dict(inputs or {}), fingerprint, code, toolchain))
        if ref is None:
            raise _Miss(stage)
        return ref


def resolve_cached(plan: RunPlan, store: ArtifactStore, scenes: list[SceneRecord],
                   on_done: Callable[[str, Any], None] | None = None, run: str = "") -> dict[str, ArtifactRef]:
    """The graph's tasks whose artifacts the store holds, found in this process: each scene's
    stages in order until its first miss, then the cities and the report whose inputs all
    resolved. A task whose lookup raises is left to the executor (which reports the error as usual)."""
    graph, _ = build_graph(plan, _ProbeStore(store.root), scenes, run)
    resolved: dict[str, ArtifactRef] = {}
    for key, (task, *deps) in graph.items():  # upstream keys come first
        started = time.perf_counter()
        if not all(k in resolved for k in _keys(deps)):
            continue
        try:
            ref = task.run(*_values(deps, resolved))
        except Exception:  # a miss, or an error the executor will report
            continue
        resolved[key] = dataclasses.replace(ref, task_s=time.perf_counter() - started)
        if on_done is not None:
            on_done(key, resolved[key])
    return resolved


def _keys(deps: Any) -> list[str]:
    """The task keys in a task's (nested) arguments."""
    return [deps] if isinstance(deps, str) else [k for d in deps for k in _keys(d)]


def _values(deps: Any, resolved: dict[str, ArtifactRef]) -> Any:
    """The arguments with each key replaced by its value, as Dask passes them."""
    if isinstance(deps, str):
        return resolved[deps]
    return [_values(d, resolved) for d in deps]
