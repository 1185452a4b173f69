"""Where the DAG runs: in-process (`sync`), a `distributed.LocalCluster` (default) or an existing
Dask cluster (`tcp://host:8786`, or `DASK_SCHEDULER_ADDRESS`). Both run the same graph dict.

Distributed runs:
- Before any task, every worker (and every worker that joins later) imports the project modules
  the run's stages use (`prepare`, a worker plugin), in one thread: a task never imports a module
  while the worker's other thread unpickles the next task (two threads importing one module see
  it half-initialised).
- A run fails with `NoWorkersError` when no worker has been connected to the scheduler for
  `no_worker_timeout_s` (a cluster that lost every worker otherwise waits forever), or, while tasks
  that need worker resources (`GPU=1`) are still to run, no worker offering them has been (the
  only GPU worker died: the CPU workers cannot run them); the artifacts already published stay in
  the store.
- A task's own exception (a `TimeoutError` included) is its result; only the client's wait for a
  task to finish is cut into polls (`distributed.wait`), never the task.
- `distributed` is imported only by the distributed executor: a sync run never loads it.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import importlib
import logging
import os
import re
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from functools import partial
from typing import Any, Protocol

log = logging.getLogger(__name__)

SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
DEFAULT_NO_WORKER_TIMEOUT_S = 300.0
_ADDRESS_RE = re.compile(r"^(tcp|tls|ucx|inproc|ws|wss)://\S+$")
_WORKER_MEMORY_BYTES = 2 << 30  # a worker holds one scene's tables at a time; 2 GiB is ample
_POLL_S = 0.05  # how often the client looks for finished tasks
_WORKER_CHECK_S = 1.0  # how often it asks the scheduler whether any worker is connected

Graph = Mapping[str, Any]
OnDone = Callable[[str, Any], None]
Resources = Mapping[str, Mapping[str, float]]  # task key -> Dask worker resources it needs


class SchedulerError(ValueError):
    """A `--scheduler` value that is not `sync` or a reachable Dask scheduler address."""


class NoWorkersError(RuntimeError):
    """No worker has been connected to the scheduler for the run's no-worker timeout."""


class Executor(Protocol):
    @property
    def description(self) -> str:
        """What runs the tasks, in words (for the log)."""

    def prepare(self, modules: Sequence[str]) -> None:
        """Import these modules where the tasks will run, before any task runs."""

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one task (on a worker where there are workers) and return its value."""

    def run_graph(self, graph: Graph, keys: list[str], on_done: OnDone, *,
                  resources: Resources | None = None) -> dict[str, Any]:
        """Run the graph; `on_done(key, value)` as each key finishes (value: result or exception).
        `resources`: per key, the Dask worker resources its task needs (e.g. {"GPU": 1})."""


class SyncExecutor:
    """Everything in this process, in dependency order (for debugging and small runs)."""

    description = "sync (in-process)"

    def prepare(self, modules: Sequence[str]) -> None:
        """Nothing to do: the tasks run in this thread, which imports as it goes."""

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


def import_modules_plugin(modules: Sequence[str]) -> Any:
    """A worker plugin importing `modules` when a worker starts (or now, if it runs)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class ImportModules(WorkerPlugin):
        def __init__(self, names: Sequence[str]):
            self.modules = tuple(names)

        def setup(self, worker: Any) -> None:
            for name in self.modules:
                try:
                    importlib.import_module(name)
                except Exception as error:  # noqa: BLE001 - a task that needs it will say why
                    log.warning("worker %s: cannot import %s (%s)", getattr(worker, "address", "?"), name, error)

    return ImportModules(modules)


class _NoWorkerDeadline:
    """Raises `NoWorkersError` once the scheduler has had no worker for `timeout_s` (None: never), or,
    while `needed()` names resource sets (tasks still to run need them), no worker offering one of them."""

    def __init__(self, client: Any, timeout_s: float | None,
                 needed: Callable[[], set[tuple[tuple[str, float], ...]]] | None = None):
        self.client = client
        self.timeout_s = timeout_s
        self.needed = needed
        self.last_seen = time.monotonic()
        self.last_offered: dict[tuple[tuple[str, float], ...], float] = {}
        self.next_check = 0.0

    def check(self) -> None:
        now = time.monotonic()
        if self.timeout_s is None or now < self.next_check:
            return
        self.next_check = now + _WORKER_CHECK_S
        try:
            workers = [info.get("resources") or {} for info in self.client.scheduler_info()["workers"].values()]
        except Exception:  # noqa: BLE001 - a scheduler we cannot ask has no worker for us
            workers = []
        address = self.client.scheduler.address
        if workers:
            self.last_seen = now
        elif now - self.last_seen >= self.timeout_s:
            raise NoWorkersError(
                f"no Dask worker has been connected to the scheduler at {address} for {now - self.last_seen:.0f} s "
                f"(--timeout {self.timeout_s:g}): giving up. Every artifact finished so far is in the cache; start "
                f"workers (`dask worker {address}`) and run again to go on from there")
        for wanted in (self.needed() if self.needed is not None else set()):
            if any(all(offer.get(name, 0) >= amount for name, amount in wanted) for offer in workers):
                self.last_offered[wanted] = now
                continue
            since = self.last_offered.setdefault(wanted, now)
            if now - since >= self.timeout_s:
                spec = " ".join(f"{name}={amount:g}" for name, amount in wanted)
                raise NoWorkersError(
                    f"no Dask worker offering {spec} has been connected to the scheduler at {address} for "
                    f"{now - since:.0f} s (--timeout {self.timeout_s:g}) while tasks that need it wait: giving up. "
                    f"Every artifact finished so far is in the cache; start one (`dask worker {address} "
                    f"--resources \"{spec}\"`) and run again to go on from there")


def _wait(future: Any, deadline: _NoWorkerDeadline) -> None:
    """Until `future` is finished (done, failed or cancelled), checking the deadline between polls."""
    from distributed import wait

    while not future.done():
        try:
            wait(future, timeout=_WORKER_CHECK_S)
        except TimeoutError:  # the poll's own timeout: the future is not finished yet
            deadline.check()


class DistributedExecutor:
    """A `distributed.Client`: tasks run on its workers, results stream back as they finish.
    `no_worker_timeout_s`: fail when no worker has been connected for that long (None: wait forever)."""

    def __init__(self, client: Any, *, no_worker_timeout_s: float | None = DEFAULT_NO_WORKER_TIMEOUT_S):
        self.client = client
        self.no_worker_timeout_s = no_worker_timeout_s
        self.description = f"dask.distributed at {client.scheduler.address}"

    def prepare(self, modules: Sequence[str]) -> None:
        name = "histrackmap-imports-" + hashlib.sha256(" ".join(sorted(modules)).encode()).hexdigest()[:12]
        self.client.register_plugin(import_modules_plugin(sorted(modules)), name=name)

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """The task's value; its exception (whatever it is, a TimeoutError too) is raised here."""
        deadline = _NoWorkerDeadline(self.client, self.no_worker_timeout_s)
        future = self.client.submit(fn, *args, pure=False)
        try:
            value = self._gather(future, deadline)
        finally:
            future.release()
        if isinstance(value, BaseException):
            raise value
        return value

    @staticmethod
    def _gather(future: Any, deadline: _NoWorkerDeadline) -> Any:
        """The value of a finished future, or the exception of a task that raised or could not run at
        all. Waits under the deadline: the worker holding a result may die before it is fetched, and
        the result is then recomputed, which needs a worker."""
        while True:
            _wait(future, deadline)
            try:
                return future.result(timeout=_WORKER_CHECK_S)
            except TimeoutError:
                if future.status == "error":  # the task's own TimeoutError
                    return future.exception()
                deadline.check()  # finished, but its result went with its worker: recomputed
            except Exception as error:  # noqa: BLE001 - the task raised, a worker died or it could not run
                return error

    def run_graph(self, graph: Graph, keys: list[str], on_done: OnDone, *,
                  resources: Resources | None = None) -> dict[str, Any]:
        """Tasks with `resources` run only on workers that offer them (`dask worker --resources GPU=1`);
        a SchedulerError when no connected worker does (the run would wait for one forever)."""
        from distributed import as_completed

        if resources:
            self._check_resources(resources)
        waiting = {key: tuple(sorted(need.items())) for key, need in (resources or {}).items() if key in keys}
        deadline = _NoWorkerDeadline(self.client, self.no_worker_timeout_s,
                                     needed=lambda: set(waiting.values()))
        futures = self.client.get(_with_resources(graph, resources or {}), keys, sync=False)
        values: dict[str, Any] = {}
        finished = as_completed(futures)
        try:
            while not finished.is_empty():
                batch = finished.next_batch(block=False)
                if not batch:
                    deadline.check()
                    time.sleep(_POLL_S)
                    continue
                for future in batch:
                    value = self._gather(future, deadline)
                    values[future.key] = value
                    waiting.pop(future.key, None)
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
def local_cluster(n_workers: int) -> Iterator[Any]:
    """A `LocalCluster` of single-threaded worker processes, on loopback, with no dashboard.

    The scheduler always serves HTTP (its health and metrics routes); left to its default it tries
    port 8787 and warns when another cluster holds it, though no dashboard was asked for: so it
    gets a free loopback port instead."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                      silence_logs=logging.WARNING) as cluster:
        try:
            yield cluster
        finally:
            _stop_workers(cluster, WORKER_EXIT_S)


WORKER_EXIT_S = 20.0
"""How long a LocalCluster's worker process may take to exit once asked to close, before it is killed."""


def _stop_workers(cluster: Any, timeout_s: float) -> None:
    """Close the cluster's workers, each process given `timeout_s` to exit, before the cluster closes.

    The cluster's own close allows a worker process 4 s (`Nanny.close`'s default 5 s x 0.8), which a
    busy machine (a niced run under load) does not always give a worker that ran the network, even one
    that skips its interpreter's teardown (`exit_without_teardown_plugin`). A worker still alive after
    `timeout_s` is real trouble, and is killed with the nanny's warning."""
    import asyncio

    async def close_all() -> None:
        await asyncio.gather(*(worker.close(timeout=timeout_s, reason="run-finished")
                               for worker in list(cluster.workers.values())), return_exceptions=True)

    try:
        cluster.sync(close_all)
    except Exception as error:  # noqa: BLE001 - the cluster's own close still stops whatever is left
        log.debug("closing the LocalCluster's workers: %s", error)


@contextlib.contextmanager
def _local_executor(n_workers: int, no_worker_timeout_s: float | None) -> Iterator[Executor]:
    from distributed import Client

    log.info("starting a LocalCluster with %d worker process(es)", n_workers)
    with _quiet("distributed"), local_cluster(n_workers) as cluster, Client(cluster) as client:
        client.register_plugin(exit_without_teardown_plugin(), name="histrackmap-exit-without-teardown")
        yield DistributedExecutor(client, no_worker_timeout_s=no_worker_timeout_s)


def exit_without_teardown_plugin() -> Any:
    """A worker plugin: once its worker has closed, the process exits at once (`os._exit(0)` from the
    last atexit handler, after flushing logs and streams) instead of tearing down an interpreter that
    loaded torch, which took 1-3 s and made a normal run end with "Worker process still alive after
    4.0 seconds, killing" (the nanny's allowance). Only for the workers of our own LocalCluster."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class ExitWithoutTeardown(WorkerPlugin):
        def setup(self, worker: Any) -> None:
            atexit.register(_exit_now)  # registered last, run first

    return ExitWithoutTeardown()


def _exit_now() -> None:
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(0)


class LazyExecutor:
    """An executor opened (`start()`, a context manager) when the first task must run on it, closed
    with this one: a run whose every artifact is cached is resolved in this process and never starts
    the LocalCluster (seconds) nor makes its workers import the stages' modules (torch among them).
    `description` says which until then."""

    def __init__(self, start: Callable[[], contextlib.AbstractContextManager[Executor]], pending: str):
        self._start, self._pending = start, pending
        self._stack = contextlib.ExitStack()
        self._inner: Executor | None = None

    @property
    def started(self) -> bool:
        return self._inner is not None

    @property
    def description(self) -> str:
        return self._inner.description if self._inner is not None else self._pending

    def _executor(self) -> Executor:
        if self._inner is None:
            self._inner = self._stack.enter_context(self._start())
        return self._inner

    def prepare(self, modules: Sequence[str]) -> None:
        self._executor().prepare(modules)

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        return self._executor().call(fn, *args)

    def run_graph(self, graph: Graph, keys: list[str], on_done: OnDone, *,
                  resources: Resources | None = None) -> dict[str, Any]:
        return self._executor().run_graph(graph, keys, on_done, resources=resources)

    def __enter__(self) -> "LazyExecutor":
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()


@contextlib.contextmanager
def open_executor(scheduler: str | Any | None = None, *, workers: int | None = None,
                  no_worker_timeout_s: float | None = DEFAULT_NO_WORKER_TIMEOUT_S) -> Iterator[Executor]:
    """`scheduler`: None (DASK_SCHEDULER_ADDRESS if set, else a LocalCluster), "local", "sync", an
    address like "tcp://host:8786", or an existing `distributed.Client` (left open). The LocalCluster
    starts when the first task needs it (`LazyExecutor`): not at all for a fully cached run."""
    if scheduler is not None and not isinstance(scheduler, str):
        yield DistributedExecutor(scheduler, no_worker_timeout_s=no_worker_timeout_s)
        return
    spec = scheduler or os.environ.get(SCHEDULER_ENV) or "local"
    if spec == "sync":
        yield SyncExecutor()
        return
    if spec == "local":
        n_workers = workers or default_worker_count()
        with LazyExecutor(partial(_local_executor, n_workers, no_worker_timeout_s),
                          f"a LocalCluster of {n_workers} worker process(es), started when a task needs one") as lazy:
            yield lazy
        return
    if not _ADDRESS_RE.match(spec):
        raise SchedulerError(f"--scheduler {spec!r}: expected 'sync', 'local' or a scheduler address like "
                             "tcp://host:8786")
    from distributed import Client

    try:
        client = Client(spec, timeout="20s")
    except (OSError, TimeoutError) as error:
        raise SchedulerError(f"cannot reach the Dask scheduler at {spec} ({error}); start one with "
                             "`dask scheduler` and `dask worker <address>`") from error
    with client:
        yield DistributedExecutor(client, no_worker_timeout_s=no_worker_timeout_s)
