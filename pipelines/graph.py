"""The run's Dask graph: one `GuardedStage` task per (scene, stage), one city task per (dataset,
location), a report task over all of them; and `resolve_cached`, which finds in this process the
tasks whose artifacts the store already holds.

Task keys are `stage|dataset|scene|run` (`city|dataset|location|run`: `pipelines.city_graph`,
`report|run`): Dask shares a
result between graphs by key name, so the run's id in every key keeps two runs on one client
(other configs, other stores) from ever receiving each other's results.
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

from pipelines.cache import ArtifactRef, ArtifactStore, StoreWriteError, action_key
from pipelines.city_graph import add_city_tasks, city_groups, city_key, task_key  # noqa: F401 - dag reads them here
from pipelines.plan import RunPlan
from pipelines.stages.common import DatasetRef, SceneRecord, StageFailure, describe_error
from pipelines.stages.evaluate import run_evaluate
from pipelines.stages.extract import run_extract
from pipelines.stages.gt_tracks import run_gt_tracks
from pipelines.stages.merge import run_merge
from pipelines.stages.predict import PredictConfig, run_predict
from pipelines.stages.render import run_render

@dataclass(frozen=True)
class GuardedStage:
    """A graph task: pass an upstream failure on, else run the stage and turn an error into a
    `StageFailure` (with the traceback) instead of raising."""

    stage: str
    scene_id: str
    run: Callable[..., ArtifactRef]

    def __call__(self, *inputs: Any) -> ArtifactRef | StageFailure:
        for value in inputs:
            if isinstance(value, StageFailure):
                return value
        started = time.perf_counter()
        try:
            ref = self.run(*inputs)
        except Exception as error:  # any failure of one scene is reported, never fatal to the run
            return StageFailure(scene_id=self.scene_id, stage=self.stage, message=describe_error(error),
                                detail=traceback.format_exc(), store_write=isinstance(error, StoreWriteError))
        return dataclasses.replace(ref, task_s=time.perf_counter() - started)


def build_graph(plan: RunPlan, store: ArtifactStore, scenes: list[SceneRecord], run: str = "") -> tuple[
        dict[str, Any], dict[str, tuple[SceneRecord, str]]]:
    """The graph dict and, per key, which (scene, stage) it is; keys end in `run` (`task_key`). The
    report key is "report|run"."""
    forced = plan.forced
    by_dataset = {d.dataset: d for d in plan.datasets}
    graph: dict[str, Any] = {}
    labels: dict[str, tuple[SceneRecord, str]] = {}

    run_token = run

    def add(stage: str, scene: SceneRecord, task: Callable[..., ArtifactRef], *deps: str) -> None:
        key = task_key(stage, scene, run_token)
        graph[key] = (GuardedStage(stage, scene.scene_id, task), *deps)
        labels[key] = (scene, stage)

    for scene in scenes:
        dataset = by_dataset[scene.dataset]
        k = partial(task_key, scene=scene, run=run_token)
        add("extract", scene, partial(run_extract, store, dataset, scene, plan.extract, force="extract" in forced))
        if not plan.track_gt:
            continue
        add("gt_tracks", scene, partial(run_gt_tracks, store, config=plan.gt_tracks_config,
                                        force="gt_tracks" in forced), k("extract"))
        predict = plan.predict_for(scene.dataset)
        if predict is None:
            continue
        if predict.needs_gt:
            add("predict", scene, partial(run_predict, store, config=predict, dataset=dataset,
                                          force="predict" in forced), k("extract"), k("gt_tracks"))
        else:
            add("predict", scene, partial(_predict_without_gt, store, config=predict, dataset=dataset,
                                          force="predict" in forced), k("extract"))
        add("merge", scene, partial(run_merge, store, config=plan.merge, force="merge" in forced),
            k("extract"), k("predict"))
        add("evaluate", scene, partial(run_evaluate, store, config=plan.evaluate, force="evaluate" in forced),
            k("extract"), k("gt_tracks"), k("predict"), k("merge"))
        add("render", scene, partial(run_render, store, config=plan.render, force="render" in forced),
            k("extract"), k("merge"), k("evaluate"))
        if plan.city is not None:
            from pipelines.stages.gap import GapConfig, run_gap

            add("gap", scene, partial(run_gap, store, config=GapConfig(roi=plan.city.city.roi), dataset=dataset,
                                      scene=scene, force="gap" in forced),
                k("extract"), k("gt_tracks"), k("merge"))
    cities = add_city_tasks(graph, plan, store, scenes, run_token) if plan.city is not None else []
    if plan.report is not None:
        from pipelines.stages.report import ReportTask

        roots = tuple((d.dataset, d.root) for d in plan.datasets)
        graph[report_key(run_token)] = (
            ReportTask(store=store, scenes=tuple(scenes), stages=plan.scene_stages, config=plan.report, roots=roots,
                       force="report" in forced),
            [[task_key(stage, scene, run_token) for stage in plan.scene_stages] for scene in scenes], cities)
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
            fingerprint: Any = None, code: str | None = None, force: bool = False) -> ArtifactRef:
        if force:
            raise _Miss(stage)
        ref = self.lookup(stage, action_key(stage, version, config, dict(inputs or {}), fingerprint, code))
        if ref is None:
            raise _Miss(stage)
        return ref


def resolve_cached(plan: RunPlan, store: ArtifactStore, scenes: list[SceneRecord],
                   on_done: Callable[[str, Any], None] | None = None, run: str = "") -> dict[str, ArtifactRef]:
    """The graph's tasks whose artifacts the store holds, found in this process: each scene's
    stages in order until its first miss, then the report if every scene resolved. A task whose
    lookup raises is left to the executor (which reports the error as usual)."""
    graph, _ = build_graph(plan, _ProbeStore(store.root), scenes, run)
    resolved: dict[str, ArtifactRef] = {}
    for key, (task, *deps) in graph.items():  # upstream keys come first
        started = time.perf_counter()
        if key == report_key(run):
            if not all(k in resolved for row in deps[0] for k in row) or not all(k in resolved for k in deps[1]):
                continue
            value = task([[resolved[k] for k in row] for row in deps[0]], [resolved[k] for k in deps[1]])
            if not isinstance(value, ArtifactRef):
                continue
            ref = value
        else:
            if not all(d in resolved for d in deps):
                continue
            try:
                ref = task.run(*[resolved[d] for d in deps])
            except Exception:  # a miss, or an error the executor will report
                continue
        resolved[key] = dataclasses.replace(ref, task_s=time.perf_counter() - started)
        if on_done is not None:
            on_done(key, resolved[key])
    return resolved
