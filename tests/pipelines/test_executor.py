"""The distributed executor's edges (issue 18): a task's own TimeoutError, runs sharing a client, the only
GPU worker lost while CPU workers live, worker addresses kept out of reports, a warm rerun that needs no
worker, and sync runs that never load `distributed`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import DistributedExecutor, NoWorkersError, open_executor
from pipelines.stages.common import DatasetRef

REPO_ROOT = Path(__file__).resolve().parents[2]
SCENES = ("scene-0103", "scene-0916")

# the tasks below are this module's functions: sent by value, workers need not import the test module
__import__("cloudpickle").register_pickle_by_value(sys.modules[__name__])


def _task_timing_out() -> None:
    raise TimeoutError("the task's own timeout (e.g. a socket it waited on)")


def _sleep_then(value: int, seconds: float) -> int:
    time.sleep(seconds)
    return value


def _in_thread(fn, limit_s: float):  # noqa: ANN001, ANN202 - (the value or the exception) within limit_s
    """Run `fn` in a thread; fail the test (instead of hanging it) when it takes more than `limit_s`."""
    box: dict = {}

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as error:  # noqa: BLE001 - handed to the test
            box["error"] = error

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout=limit_s)
    assert not thread.is_alive(), f"still waiting after {limit_s} s"
    return box


def test_a_task_raising_timeout_error_is_its_result_not_a_wait(dask_client):
    executor = DistributedExecutor(dask_client, no_worker_timeout_s=30)
    box = _in_thread(lambda: executor.call(_task_timing_out), 120)  # the old client looped for ever
    assert isinstance(box.get("error"), TimeoutError) and "own timeout" in str(box["error"])
    done = []
    box = _in_thread(lambda: executor.run_graph({"t": (_task_timing_out,), "ok": (_sleep_then, 7, 0.0)}, ["t", "ok"],
                                                lambda key, value: done.append(key)), 120)
    values = box["value"]
    assert isinstance(values["t"], TimeoutError) and values["ok"] == 7 and sorted(done) == ["ok", "t"]


class Recording:
    """A real executor, recording what reached it: prepare, call and run_graph."""

    def __init__(self, inner):  # noqa: ANN001
        self.inner, self.description = inner, inner.description
        self.prepared, self.called, self.sent = [], [], []

    def prepare(self, modules):  # noqa: ANN001, ANN201
        self.prepared.append(tuple(modules))
        return self.inner.prepare(modules)

    def call(self, fn, *args):  # noqa: ANN001, ANN201
        self.called.append(fn)
        return self.inner.call(fn, *args)

    def run_graph(self, graph, keys, on_done, **placement):  # noqa: ANN001, ANN201
        self.sent.append(list(keys))
        return self.inner.run_graph(graph, keys, on_done, **placement)


def _plan(root: Path, **changes) -> RunPlan:
    import dataclasses

    return dataclasses.replace(RunPlan(datasets=(DatasetRef("nuscenes", str(root), "mini_val"),)), **changes)


def test_two_runs_on_one_client_never_share_a_task_key(nuscenes_root, tmp_path, dask_client):
    """Dask hands a result to any graph asking for its key name: runs of other configs (or other stores)
    on one client must not ask for the same names."""
    from histrackmap.datasets.base import ExtractConfig
    from histrackmap.types import Roi

    with open_executor(dask_client) as executor:
        first, second = Recording(executor), Recording(executor)
        run_plan(_plan(nuscenes_root), ArtifactStore(tmp_path / "a"), first, progress=False)
        run_plan(_plan(nuscenes_root, extract=ExtractConfig(roi=Roi(100.0, 50.0))), ArtifactStore(tmp_path / "b"),
                 second, progress=False)
    sent_first = {key for keys in first.sent for key in keys}
    sent_second = {key for keys in second.sent for key in keys}
    assert len(sent_first) == len(sent_second) == 4  # extract and gt_tracks of 2 scenes each
    assert not sent_first & sent_second
    assert {key.rsplit("|", 1)[0] for key in sent_first} == {key.rsplit("|", 1)[0] for key in sent_second} == {
        f"{stage}|nuscenes|{scene}" for stage in ("extract", "gt_tracks") for scene in SCENES}


def test_a_warm_rerun_sends_nothing_to_the_workers_and_does_not_prepare_them(nuscenes_root, tmp_path, dask_client):
    store = ArtifactStore(tmp_path / "cache")
    with open_executor(dask_client) as executor:
        cold = Recording(executor)
        first = run_plan(_plan(nuscenes_root), store, cold, progress=False)
        warm = Recording(executor)
        again = run_plan(_plan(nuscenes_root), store, warm, progress=False)
    assert first.ok and cold.prepared and cold.called and cold.sent  # the cold run used the workers
    assert again.ok and again.executed == 0
    assert (warm.prepared, warm.called, warm.sent) == ([], [], [])


def _kill_own_worker() -> None:
    os._exit(1)


def test_a_worker_death_reaches_the_report_without_the_workers_address(tmp_path):
    """A task that kills its worker fails as KilledWorker, whose message names the worker's address:
    the failure recorded for the scene says `<worker>` instead."""
    import dask
    import distributed

    from pipelines.dag import as_outcome
    from pipelines.executor import local_cluster

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), local_cluster(1) as cluster, \
            distributed.Client(cluster) as client:
        executor = DistributedExecutor(client, no_worker_timeout_s=60)
        values = executor.run_graph({"extract|nuscenes|scene-0103": (_kill_own_worker,)},
                                    ["extract|nuscenes|scene-0103"], lambda key, value: None)
    error = values["extract|nuscenes|scene-0103"]
    assert isinstance(error, distributed.KilledWorker) and "tcp://127.0.0.1:" in str(error)
    failure = as_outcome(error, None, "extract")
    assert "tcp://" not in failure.message and "tcp://" not in failure.detail
    assert "<worker>" in failure.message


def _needs_gpu() -> str:
    return "predicted"


@pytest.mark.slow
def test_losing_the_only_gpu_worker_fails_within_the_deadline_while_a_cpu_worker_lives(new_dask_processes):
    import distributed

    cluster = new_dask_processes(env={"OMP_NUM_THREADS": "1"})
    cluster.start_workers(1, wait=False, extra=("--name", "gpu", "--resources", "GPU=1"))
    cluster.start_workers(1, extra=("--name", "cpu"))
    gpu_worker = cluster.workers[0]
    with distributed.Client(cluster.address, timeout="60s") as client:
        executor = DistributedExecutor(client, no_worker_timeout_s=3)
        graph = {"extract|x": (_sleep_then, 1, 4.0), "predict|x": (_needs_gpu, "extract|x")}
        killer = threading.Timer(1.0, lambda: cluster.kill_worker(gpu_worker))
        killer.start()
        started = time.monotonic()
        box = _in_thread(lambda: executor.run_graph(graph, ["extract|x", "predict|x"], lambda key, value: None,
                                                    resources={"predict|x": {"GPU": 1.0}}), 180)
        killer.join()
        assert isinstance(box.get("error"), NoWorkersError), box
        assert "offering GPU=1" in str(box["error"]) and time.monotonic() - started < 90  # deadline 3 s, a loaded CI
        assert len(client.scheduler_info()["workers"]) == 1  # the CPU worker lived on


_SYNC_RUN = """
import sys
from pipelines.cli import main
rc = main(sys.argv[1:])
print(rc, "distributed" in sys.modules, "dask.distributed" in sys.modules)
"""


def test_a_sync_run_never_imports_distributed(nuscenes_root, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    argv = ["extract", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "--scheduler", "sync", "--no-progress"]
    done = subprocess.run([sys.executable, "-c", _SYNC_RUN, *argv], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["0", "False", "False"]
    assert json.loads((tmp_path / "out" / "run.json").read_text())["executed"] > 0
