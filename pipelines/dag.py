"""A run: list the scenes, run the graph, collect what each scene and city gave.

`run_plan` lists each dataset's scenes (`index`, before the graph: the graph's shape depends on
it; a listing still valid in the store is read in this process), builds the graph
(`pipelines.graph`: one `GuardedStage` task per scene and stage) of the plan (`pipelines.plan`) and
runs it on an `Executor` (sync, LocalCluster or a remote cluster: the same graph). Before that,
`resolve_cached` looks up in this process, in dependency order, the tasks whose artifacts are in
the store already (a hit costs milliseconds here, a fresh worker's imports and a round trip
there): only the rest goes to the executor, whose workers import the run's modules first
(`Executor.prepare`, called only then), so a rerun with nothing to do sends nothing to a worker.
A task takes and returns `ArtifactRef`s only. A stage that raises becomes a `StageFailure` value
that the scene's later stages pass on, so one bad scene never stops the others. A stage that
could not write to the store (full, read-only: `StoreWriteError`) is no scene's fault: once the
graph is done, `run_plan` raises it (the CLI's exit 3), keeping every artifact published before.

Each run has a `run_id`, written into the manifest of every artifact it publishes (and, cut to
12 characters, into every task key): what the run executed is counted from that, so a result
lost with a worker and recomputed elsewhere (then a store hit) still counts as this run's work.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import uuid
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from histrackmap.datasets.base import DatasetError, ExtractConfig
from pipelines.cache import ArtifactRef, ArtifactStore, StoreWriteError
from pipelines.executor import Executor
from pipelines.graph import build_graph, city_groups, city_key, report_key, resolve_cached, task_key
from pipelines.outcome import as_outcome
from pipelines.plan import SCENE_STAGES, RunPlan, run_modules
from pipelines.progress import Progress
from pipelines.stages.common import DatasetRef, SceneRecord, StageFailure
from pipelines.stages.index import lookup_index, read_scenes, run_index

log = logging.getLogger(__name__)


class RunRefused(ValueError):
    """The run's input refused before any scene runs: an unknown scene id, a dataset or split the
    extractor cannot list (the command line's exit status 2)."""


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
        refs += [fold for city in self.cities.values() for fold in getattr(city, "folds", ())]  # city_fold steps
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


def list_run_scenes(plan: RunPlan, store: ArtifactStore, executor: Executor,
                    before_remote: Callable[[], None] | None = None) -> tuple[dict[str, ArtifactRef],
                                                                             list[SceneRecord]]:
    """Index every dataset and select the plan's scenes (`RunRefused` on input the extractor refuses or
    an unknown scene id). A listing still valid in the store is read here; only a new one goes to the
    executor (after `before_remote`)."""
    indexes: dict[str, ArtifactRef] = {}
    scenes: list[SceneRecord] = []
    for dataset in plan.datasets:
        ref = None if "index" in plan.forced else _cached_index(store, dataset, plan.extract)
        if ref is None:
            if before_remote is not None:
                before_remote()
            try:
                ref = executor.call(partial(run_index, store, dataset, plan.extract, force="index" in plan.forced))
            except DatasetError as error:
                raise RunRefused(str(error)) from error
        log.info("index %s/%s: %d scene(s) (%s)", dataset.dataset, dataset.split, ref.meta.get("n_scenes", 0),
                 "listed" if ref.executed else "cached")
        indexes[f"{dataset.dataset}/{dataset.split}"] = ref
        scenes += read_scenes(ref)
    if plan.scenes:
        known = {s.scene_id for s in scenes}
        unknown = [s for s in plan.scenes if s not in known]
        if unknown:
            shown = ", ".join(sorted(known)[:10]) + (" ..." if len(known) > 10 else "")
            raise RunRefused(f"unknown scene id(s) {', '.join(unknown)} in {', '.join(indexes)} (known: {shown})")
        wanted = set(plan.scenes)
        scenes = [s for s in scenes if s.scene_id in wanted]
    return indexes, scenes


def _cached_index(store: ArtifactStore, dataset: DatasetRef, config: ExtractConfig) -> ArtifactRef | None:
    try:
        return lookup_index(store, dataset, config)
    except (OSError, ValueError):  # this process cannot read the dataset (a remote cluster's path): ask a worker
        return None


def run_plan(plan: RunPlan, store: ArtifactStore, executor: Executor, *, progress: bool = True,
             prior: Mapping[str, ArtifactRef] | None = None) -> RunResult:
    """Run the whole plan; failures of scenes are collected in the result, never raised, but for
    the store's own: a task that could not write to the store (full, read-only) makes the run raise
    `StoreWriteError` once every task is done. The store's `run_id` names the run (a new one if it
    has none)."""
    started = time.perf_counter()
    if not store.run_id:
        store = dataclasses.replace(store, run_id=new_run_id())
    store.clean_stale_temporaries()
    prepared: list[bool] = []

    def prepare() -> None:  # once, and only when a task goes to the executor (a cached run needs no worker)
        if not prepared:
            executor.prepare(run_modules(plan))
            prepared.append(True)

    indexes, scenes = list_run_scenes(plan, store, executor, before_remote=prepare)
    run = store.run_id[:12]
    graph, labels = build_graph(plan, store, scenes, run)
    tracker = Progress(labels, plan.scene_stages, n_scenes=len(scenes), enabled=progress)
    with tracker:
        values: dict[str, Any] = resolve_cached(plan, store, scenes, tracker.on_done, run)
        todo = [key for key in graph if key not in values]
        if todo:
            prepare()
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
            value = as_outcome(values.get(task_key(stage, scene, run)), scene, stage)
            if isinstance(value, ArtifactRef):
                refs[stage] = value
            elif failure is None:
                failure = value
        result.scenes.append(SceneResult(scene=scene, refs=refs, failure=failure))
        if failure is not None:
            result.failures.append(failure)
    for (dataset, location), _ in city_groups(scenes).items() if plan.city is not None else []:
        city = as_outcome(values.get(city_key(dataset, location, run)), None, "city")
        if isinstance(city, ArtifactRef):
            result.cities[(dataset, location)] = city
        else:
            log.error("city %s/%s failed: %s", dataset, location, city.message)
            result.failures.append(city)
    if report_key(run) in graph:
        report = as_outcome(values.get(report_key(run)), None, "report")
        if isinstance(report, ArtifactRef):
            result.report = report
        else:
            log.error("report failed: %s\n%s", report.message, report.detail)
            result.failures.append(report)
    result.wall_s = time.perf_counter() - started
    unwritable = [f for f in result.failures if f.store_write]
    if unwritable:  # a full or read-only store fails the run, not the scene that hit it first
        first = unwritable[0]
        from pipelines.registry import BY_NAME, Kind

        kind = BY_NAME[first.stage].kind if first.stage in BY_NAME else None
        where_by_kind = {Kind.SCENE: f"scene {first.scene_id}, ", Kind.LOCATION: f"location {first.scene_id}, "}
        where = where_by_kind.get(kind, "") if kind is not None else ""
        raise StoreWriteError(f"{first.message.removeprefix('StoreWriteError: ')} ({where}stage {first.stage}; "
                              f"{len(unwritable)} task(s) could not write to the store, the artifacts published before "
                              "stay in it)")
    return result


__all__ = ["RunPlan", "RunRefused", "RunResult", "SCENE_STAGES", "SceneResult", "as_outcome", "build_graph",
           "list_run_scenes", "new_run_id", "run_modules", "run_plan", "task_key"]
