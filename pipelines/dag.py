"""The run's Dask graph: one task per (scene, stage), a report task over all scenes.

`run_plan` lists each dataset's scenes (`index`, one task per dataset, before the graph: the graph's
shape depends on it), builds a plain Dask graph dict whose tasks are `GuardedStage` callables, and
runs it on an `Executor` (sync, LocalCluster or a remote cluster: the same graph). Before that,
`resolve_cached` looks up in this process, in dependency order, the tasks whose artifacts are in
the store already (a hit costs milliseconds here, a fresh worker's imports and a round trip
there): only the rest goes to the executor, and a rerun with nothing to do needs no worker. A task takes
and returns `ArtifactRef`s only. A stage that raises becomes a `StageFailure` value that the
scene's later stages pass on, so one bad scene never stops the others. A stage that could not
write to the store (full, read-only: `StoreWriteError`) is no scene's fault: once the graph is
done, `run_plan` raises it (the CLI's exit 3), keeping every artifact published before.

Each run has a `run_id`, written into the manifest of every artifact it publishes: what the run
executed is counted from that, so a result lost with a worker and recomputed elsewhere (then a
store hit) still counts as this run's work.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import traceback
import uuid
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from histrackmap.datasets.base import ExtractConfig
from pipelines.cache import ArtifactRef, ArtifactStore, StoreWriteError, action_key
from pipelines.city_graph import add_city_tasks, city_groups, city_key, task_key
from pipelines.codedigest import module_closure
from pipelines.executor import Executor
from pipelines.stages import forced_closure
from pipelines.stages.common import DatasetRef, SceneRecord, StageFailure, describe_error
from pipelines.stages.evaluate import EvaluateConfig, run_evaluate
from pipelines.stages.extract import run_extract
from pipelines.stages.gt_tracks import GtTracksConfig, run_gt_tracks
from pipelines.stages.index import read_scenes, run_index
from pipelines.stages.merge import MergeStageConfig, run_merge
from pipelines.stages.predict import PredictConfig, run_predict
from pipelines.stages.render import RenderConfig, run_render

log = logging.getLogger(__name__)

SCENE_STAGES = ("extract", "gt_tracks", "predict", "merge", "evaluate", "render")


@dataclass(frozen=True)
class RunPlan:
    """Everything a run depends on. `predict` None: stop after `gt_tracks` (the extract command);
    `track_gt` False: stop after `extract`."""

    datasets: tuple[DatasetRef, ...]
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    gt_tracks: GtTracksConfig | None = None  # None: GtTracksConfig(roi=extract.roi)
    track_gt: bool = True
    predict: PredictConfig | None = None
    predict_by_dataset: tuple[tuple[str, PredictConfig], ...] = ()  # overrides `predict` for these datasets
    merge: MergeStageConfig | None = None
    evaluate: EvaluateConfig | None = None
    render: RenderConfig = field(default_factory=RenderConfig)
    report: Any = None  # pipelines.stages.report.ReportConfig
    city: Any = None  # pipelines.stages.city.CityStageConfig: one city map per location (None: none)
    scenes: tuple[str, ...] = ()  # only these scene ids (every scene when empty)
    force: frozenset[str] = frozenset()  # as given; `forced` adds what is downstream
    # Dask worker resources every predict task needs, e.g. (("GPU", 1.0),): predict runs only on the
    # workers started with them (`dask worker --resources GPU=1`); the others extract, merge, evaluate
    predict_resources: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if not self.datasets:
            raise ValueError("a run needs at least one dataset")
        kinds = [d.dataset for d in self.datasets]
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"one dataset of each kind per run, got {', '.join(kinds)}")
        if self.predict is not None and not self.track_gt:
            raise ValueError("predictions are scored against GT tracks: track_gt must be on")
        wanted = (self.predict, self.merge, self.evaluate, self.report)
        if any(w is not None for w in wanted) and not all(w is not None for w in wanted):
            raise ValueError("predict, merge, evaluate and report go together (all set or none)")
        forced_closure(self.force)  # unknown stage names fail here
        if self.city is not None and self.merge is None:
            raise ValueError("city maps fuse the scenes' merged maps: predict, merge, evaluate and report must be set")
        if any(not name or amount <= 0 for name, amount in self.predict_resources):
            raise ValueError(f"predict resources need a name and an amount > 0, got {self.predict_resources}")

    @property
    def forced(self) -> frozenset[str]:
        return forced_closure(self.force)

    @property
    def scene_stages(self) -> tuple[str, ...]:
        if self.predict is not None:
            return SCENE_STAGES + (("gap",) if self.city is not None else ())
        return ("extract", "gt_tracks") if self.track_gt else ("extract",)

    def predict_for(self, dataset: str) -> PredictConfig | None:
        """The predict config of `dataset`'s scenes (e.g. one network checkpoint per camera rig)."""
        return dict(self.predict_by_dataset).get(dataset, self.predict)

    @property
    def gt_tracks_config(self) -> GtTracksConfig:
        return self.gt_tracks or GtTracksConfig(roi=self.extract.roi)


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


@dataclass
class SceneResult:
    scene: SceneRecord
    refs: dict[str, ArtifactRef]
    failure: StageFailure | None


@dataclass
class RunResult:
    """What a run did. `executed` counts the stages that ran (not served from the store)."""

    plan: RunPlan
    indexes: dict[str, ArtifactRef]  # dataset -> index artifact
    scenes: list[SceneResult]
    report: ArtifactRef | None = None
    cities: dict[tuple[str, str], ArtifactRef] = field(default_factory=dict)  # (dataset, location) -> city artifact
    failures: list[StageFailure] = field(default_factory=list)
    prior: dict[str, ArtifactRef] = field(default_factory=dict)  # e.g. demo_data, made before the run
    wall_s: float = 0.0
    run_id: str = ""

    def all_refs(self) -> list[ArtifactRef]:
        refs = list(self.prior.values()) + list(self.indexes.values())
        refs += [ref for scene in self.scenes for ref in scene.refs.values()]
        refs += list(self.cities.values())
        return refs + ([self.report] if self.report is not None else [])

    @property
    def executed_by_stage(self) -> dict[str, int]:
        """Artifacts this run computed, per stage: the ones it published (by run id) or computed."""
        counts = Counter(ref.stage for ref in self.all_refs()
                         if ref.executed or (self.run_id and ref.run_id == self.run_id))
        return dict(sorted(counts.items()))

    @property
    def executed(self) -> int:
        return sum(self.executed_by_stage.values())

    @property
    def ok(self) -> bool:
        return not self.failures


def new_run_id() -> str:
    return uuid.uuid4().hex


def run_modules(plan: RunPlan) -> tuple[str, ...]:
    """Every project module the plan's tasks may import (what a worker imports before any task)."""
    stages = ("index",) + plan.scene_stages + (("report",) if plan.report is not None else ())
    modules = {"pipelines.dag"}
    if plan.city is not None:
        stages += ("city",)
    for stage in stages:
        modules |= set(module_closure(f"pipelines.stages.{stage}", reader_rule=False))
    return tuple(sorted(modules))


def list_run_scenes(plan: RunPlan, store: ArtifactStore, executor: Executor) -> tuple[dict[str, ArtifactRef],
                                                                                       list[SceneRecord]]:
    """Index every dataset (DatasetError on bad input: fatal) and select the plan's scenes."""
    indexes: dict[str, ArtifactRef] = {}
    scenes: list[SceneRecord] = []
    for dataset in plan.datasets:
        ref = executor.call(partial(run_index, store, dataset, plan.extract, force="index" in plan.forced))
        log.info("index %s/%s: %d scene(s) (%s)", dataset.dataset, dataset.split, ref.meta.get("n_scenes", 0),
                 "listed" if ref.executed else "cached")
        indexes[f"{dataset.dataset}/{dataset.split}"] = ref
        scenes += read_scenes(ref)
    if plan.scenes:
        known = {s.scene_id for s in scenes}
        unknown = [s for s in plan.scenes if s not in known]
        if unknown:
            shown = ", ".join(sorted(known)[:10]) + (" ..." if len(known) > 10 else "")
            raise ValueError(f"unknown scene id(s) {', '.join(unknown)} in {', '.join(indexes)} (known: {shown})")
        wanted = set(plan.scenes)
        scenes = [s for s in scenes if s.scene_id in wanted]
    return indexes, scenes


def build_graph(plan: RunPlan, store: ArtifactStore, scenes: list[SceneRecord]) -> tuple[dict[str, Any],
                                                                                          dict[str, tuple[SceneRecord, str]]]:
    """The graph dict and, per key, which (scene, stage) it is. The report key is "report"."""
    forced = plan.forced
    by_dataset = {d.dataset: d for d in plan.datasets}
    graph: dict[str, Any] = {}
    labels: dict[str, tuple[SceneRecord, str]] = {}

    def add(stage: str, scene: SceneRecord, run: Callable[..., ArtifactRef], *deps: str) -> None:
        key = task_key(stage, scene)
        graph[key] = (GuardedStage(stage, scene.scene_id, run), *deps)
        labels[key] = (scene, stage)

    for scene in scenes:
        dataset = by_dataset[scene.dataset]
        k = partial(task_key, scene=scene)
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

            add("gap", scene, partial(run_gap, store, config=GapConfig(roi=plan.city.city.roi), force="gap" in forced),
                k("extract"), k("gt_tracks"), k("merge"))
    cities = add_city_tasks(graph, plan, store, scenes) if plan.city is not None else []
    if plan.report is not None:
        from pipelines.stages.report import ReportTask

        roots = tuple((d.dataset, d.root) for d in plan.datasets)
        graph["report"] = (ReportTask(store=store, scenes=tuple(scenes), stages=plan.scene_stages, config=plan.report,
                                      roots=roots, force="report" in forced),
                           [[task_key(stage, scene) for stage in plan.scene_stages] for scene in scenes], cities)
    return graph, labels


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
                   on_done: Callable[[str, Any], None] | None = None) -> dict[str, ArtifactRef]:
    """The graph's tasks whose artifacts the store holds, found in this process: each scene's
    stages in order until its first miss, then the report if every scene resolved. A task whose
    lookup raises is left to the executor (which reports the error as usual)."""
    graph, _ = build_graph(plan, _ProbeStore(store.root), scenes)
    resolved: dict[str, ArtifactRef] = {}
    for key, (task, *deps) in graph.items():  # upstream keys come first
        started = time.perf_counter()
        if key == "report":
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


def run_plan(plan: RunPlan, store: ArtifactStore, executor: Executor, *, progress: bool = True,
             prior: Mapping[str, ArtifactRef] | None = None) -> RunResult:
    """Run the whole plan; failures of scenes are collected in the result, never raised, but for
    the store's own: a task that could not write to the store (full, read-only) makes the run raise
    `StoreWriteError` once every task is done. The store's `run_id` names the run (a new one if it
    has none)."""
    from pipelines.progress import Progress

    started = time.perf_counter()
    if not store.run_id:
        store = dataclasses.replace(store, run_id=new_run_id())
    store.clean_stale_temporaries()
    executor.prepare(run_modules(plan))
    indexes, scenes = list_run_scenes(plan, store, executor)
    graph, labels = build_graph(plan, store, scenes)
    tracker = Progress(labels, plan.scene_stages, n_scenes=len(scenes), enabled=progress)
    with tracker:
        values: dict[str, Any] = resolve_cached(plan, store, scenes, tracker.on_done)
        todo = [key for key in graph if key not in values]
        if todo:
            pending = {key: values.get(key, task) for key, task in graph.items()}
            placement = {}
            if plan.predict_resources:  # only the predict tasks still to run (a cached one needs no worker)
                placement["resources"] = {key: dict(plan.predict_resources) for key in todo
                                          if key in labels and labels[key][1] == "predict"}
            values.update(executor.run_graph(pending, todo, tracker.on_done, **placement))
    result = RunResult(plan=plan, indexes=indexes, scenes=[], prior=dict(prior or {}), run_id=store.run_id)
    for scene in scenes:
        refs: dict[str, ArtifactRef] = {}
        failure: StageFailure | None = None
        for stage in plan.scene_stages:
            value = as_outcome(values.get(task_key(stage, scene)), scene, stage)
            if isinstance(value, ArtifactRef):
                refs[stage] = value
            elif failure is None:
                failure = value
        result.scenes.append(SceneResult(scene=scene, refs=refs, failure=failure))
        if failure is not None:
            result.failures.append(failure)
    for (dataset, location), _ in city_groups(scenes).items() if plan.city is not None else []:
        city = as_outcome(values.get(city_key(dataset, location)), None, "city")
        if isinstance(city, ArtifactRef):
            result.cities[(dataset, location)] = city
        else:
            log.error("city %s/%s failed: %s", dataset, location, city.message)
            result.failures.append(city)
    if "report" in graph:
        report = as_outcome(values.get("report"), None, "report")
        if isinstance(report, ArtifactRef):
            result.report = report
        else:
            log.error("report failed: %s\n%s", report.message, report.detail)
            result.failures.append(report)
    result.wall_s = time.perf_counter() - started
    unwritable = [f for f in result.failures if f.store_write]
    if unwritable:  # a full or read-only store fails the run, not the scene that hit it first
        first = unwritable[0]
        raise StoreWriteError(f"{first.message.removeprefix('StoreWriteError: ')} (scene {first.scene_id}, stage "
                              f"{first.stage}; {len(unwritable)} task(s) could not write to the store, the artifacts "
                              "published before stay in it)")
    return result


def as_outcome(value: Any, scene: SceneRecord | None, stage: str) -> ArtifactRef | StageFailure:
    """A graph value as a ref or a failure (a raised exception: the task could not run at all)."""
    if isinstance(value, (ArtifactRef, StageFailure)):
        return value
    scene_id = scene.scene_id if scene is not None else "*"
    if isinstance(value, BaseException):
        return StageFailure(scene_id=scene_id, stage=stage, message=describe_error(value),
                            detail="".join(traceback.format_exception(value)),
                            store_write=isinstance(value, StoreWriteError))
    return StageFailure(scene_id=scene_id, stage=stage, message=f"the task returned no result ({value!r})")
