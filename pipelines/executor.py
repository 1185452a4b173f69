"""Where the DAG runs: in-process (`sync`), a `distributed.LocalCluster` (default) or an existing
Dask cluster (`tcp://host:8786`, or `DASK_SCHEDULER_ADDRESS`). Both run the same graph dict."""

from __future__ import annotations

import contextlib
import logging
import os
import re
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Protocol

log = logging.getLogger(__name__)

SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
_ADDRESS_RE = re.compile(r"^(tcp|tls|ucx|inproc|ws|wss)://\S+$")
_WORKER_MEMORY_BYTES = 2 << 30  # a worker holds one scene's tables at a time; 2 GiB is ample

Graph = Mapping[str, Any]
OnDone = Callable[[str, Any], None]
Resources = Mapping[str, Mapping[str, float]]  # task key -> Dask worker resources it needs


class SchedulerError(ValueError):
    """A `--scheduler` value that is not `sync` or a reachable Dask scheduler address."""


class Executor(Protocol):
    description: str

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one task (on a worker where there are workers) and return its value."""

    def run_graph(self, graph: Graph, keys: list[str], on_done: OnDone, *,
                  resources: Resources | None = None) -> dict[str, Any]:
        """Run the graph; `on_done(key, value)` as each key finishes (value: result or exception).
        `resources`: per key, the Dask worker resources its task needs (e.g. {"GPU": 1})."""


class SyncExecutor:
    """Everything in this process, in dependency order (for debugging and small runs)."""

    description = "sync (in-process)"

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        return fn(*args)

    def run_graph(self, graph: Graph, keys: list[str], on_done: OnDone, *,
                  resources: Resources | None = None) -> dict[str, Any]:
        """`resources` place tasks on Dask workers: in-process there is one place, so they do not apply."""
        import dask.local
        from dask.callbacks import Callback

        def posttask(key: str, result: Any, dsk: Any, state: Any, worker_id: Any) -> None:
            on_done(key, result)

        with Callback(posttask=posttask):
            values = dask.local.get_sync(dict(graph), keys)
        return dict(zip(keys, values))


class DistributedExecutor:
    """A `distributed.Client`: tasks run on its workers, results stream back as they finish."""

    def __init__(self, client: Any):
        self.client = client
        self.description = f"dask.distributed at {client.scheduler.address}"

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        future = self.client.submit(fn, *args, pure=False)
        try:
            return future.result()
        finally:
            future.release()

    def run_graph(self, graph: Graph, keys: list[str], on_done: OnDone, *,
                  resources: Resources | None = None) -> dict[str, Any]:
        """Tasks with `resources` run only on workers that offer them (`dask worker --resources GPU=1`);
        a SchedulerError when no connected worker does (the run would wait for one forever)."""
        from distributed import as_completed

        if resources:
            self._check_resources(resources)
        futures = self.client.get(_with_resources(graph, resources or {}), keys, sync=False)
        values: dict[str, Any] = {}
        try:
            for future in as_completed(futures):
                try:
                    value = future.result()
                except Exception as error:  # a worker died or the task could not run at all
                    value = error
                values[future.key] = value
                on_done(future.key, value)
        finally:
            for future in futures:
                future.release()
        return values


    def _check_resources(self, resources: Resources) -> None:
        offered = [info.get("resources") or {} for info in self.client.scheduler_info()["workers"].values()]
        for wanted in {tuple(sorted(need.items())) for need in resources.values()}:
            if not any(all(worker.get(name, 0) >= amount for name, amount in wanted) for worker in offered):
                spec = " ".join(f"{name}={amount:g}" for name, amount in wanted)
                raise SchedulerError(f"no worker of {self.description} offers the resources {spec}; start one with "
                                     f"`dask worker {self.client.scheduler.address} --resources \"{spec}\"`")


def _with_resources(graph: Graph, resources: Resources) -> Any:
    """The graph, its tasks with resources in layers annotated with them (a HighLevelGraph), if any."""
    if not resources:
        return dict(graph)
    from dask.highlevelgraph import HighLevelGraph, MaterializedLayer

    groups: dict[tuple[tuple[str, float], ...], dict[str, Any]] = {}
    rest = {}
    for key, task in graph.items():
        if key in resources:
            groups.setdefault(tuple(sorted(resources[key].items())), {})[key] = task
        else:
            rest[key] = task
    layers = {"tasks": MaterializedLayer(rest)}
    for index, (wanted, tasks) in enumerate(sorted(groups.items())):
        layers[f"resources-{index}"] = MaterializedLayer(tasks, annotations={"resources": dict(wanted)})
    return HighLevelGraph(layers, {name: set() for name in layers})


@contextlib.contextmanager
def _quiet(name: str) -> Iterator[None]:
    """The in-process scheduler of a LocalCluster logs every worker start and stop at INFO: keep
    that to warnings while our own cluster runs (unless that logger was set to debug)."""
    logger = logging.getLogger(name)
    saved = logger.level
    if saved != logging.DEBUG:
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(saved)


def default_worker_count() -> int:
    """One single-threaded worker process per core, fewer if memory is short."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        memory = cores * _WORKER_MEMORY_BYTES
    return max(1, min(cores, memory // _WORKER_MEMORY_BYTES))


@contextlib.contextmanager
def open_executor(scheduler: str | Any | None = None, *, workers: int | None = None) -> Iterator[Executor]:
    """`scheduler`: None (DASK_SCHEDULER_ADDRESS if set, else a LocalCluster), "local", "sync", an
    address like "tcp://host:8786", or an existing `distributed.Client` (left open)."""
    if scheduler is not None and not isinstance(scheduler, str):
        yield DistributedExecutor(scheduler)
        return
    spec = scheduler or os.environ.get(SCHEDULER_ENV) or "local"
    if spec == "sync":
        yield SyncExecutor()
        return
    from distributed import Client, LocalCluster

    if spec == "local":
        n_workers = workers or default_worker_count()
        log.info("starting a LocalCluster with %d worker process(es)", n_workers)
        with _quiet("distributed"), LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                                 dashboard_address=None, silence_logs=logging.WARNING) as cluster, \
                Client(cluster) as client:
            yield DistributedExecutor(client)
        return
    if not _ADDRESS_RE.match(spec):
        raise SchedulerError(f"--scheduler {spec!r}: expected 'sync', 'local' or a scheduler address like "
                             "tcp://host:8786")
    try:
        client = Client(spec, timeout="20s")
    except (OSError, TimeoutError) as error:
        raise SchedulerError(f"cannot reach the Dask scheduler at {spec} ({error}); start one with "
                             "`dask scheduler` and `dask worker <address>`") from error
    with client:
        yield DistributedExecutor(client)
