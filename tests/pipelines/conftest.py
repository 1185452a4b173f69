"""Fixtures of the pipeline tests: a small generated nuScenes dataroot, AV2 log copies, a LocalCluster,
`dask scheduler` / `dask worker` subprocesses."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

T0_US = 1_533_000_000_000_000
REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def nuscenes_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two mini_val scenes (scene-0103, scene-0916) on the hand-checkable straight road."""
    from histrackmap.synthetic.nuscenes_rig import CameraRig
    from histrackmap.synthetic.nuscenes_straight_road import StraightRoad, straight_road_dataset
    from histrackmap.synthetic.nuscenes_writer import write_nuscenes_dataroot

    road = StraightRoad(origin_xy=(50.0, 40.0), heading_rad=math.radians(30.0), length_m=200.0, crossing_s_m=(120.0,))
    scenes = (
        road.scene("scene-0103", start_s_m=60.0, lane_t_m=1.75, speed_mps=10.0, n_keyframes=6, start_timestamp_us=T0_US),
        road.scene("scene-0916", start_s_m=150.0, lane_t_m=-1.75, speed_mps=-8.0, n_keyframes=5,
                   start_timestamp_us=T0_US + 100_000_000),
    )
    spec = straight_road_dataset(road, scenes, rig=CameraRig.nuscenes_default(48, 27))
    return write_nuscenes_dataroot(tmp_path_factory.mktemp("nuscenes") / "root", spec)


def copy_av2_log(av2_dataroot: Path, target_root: Path, log_id: str, split: str = "val") -> Path:
    """Copy the shared AV2 log to `target_root/sensor/<split>/<log_id>/`, the log id in the file
    names replaced too. Returns the new log folder."""
    (source,) = [p for p in (av2_dataroot / "sensor" / "val").iterdir() if p.is_dir()]
    target = target_root / "sensor" / split / log_id
    shutil.copytree(source, target)
    target.chmod(0o755)
    for path in sorted(target.rglob("*")):
        if path.is_dir():
            path.chmod(0o755)  # the shared data is read-only; the tests damage their copies
        else:
            path.chmod(0o644)
            if source.name in path.name:
                path.rename(path.with_name(path.name.replace(source.name, log_id)))
    return target


@pytest.fixture(scope="module")
def dask_client():
    """A real LocalCluster: 2 single-threaded worker processes (startup costs seconds: one per module)."""
    distributed = pytest.importorskip("distributed")
    from pipelines.executor import local_cluster

    with local_cluster(2) as cluster, distributed.Client(cluster) as client:
        yield client


class DaskProcesses:
    """`dask scheduler` and `dask worker` as real subprocesses on loopback, as a user starts them.
    Workers run without a nanny, so a killed worker stays dead."""

    def __init__(self, folder: Path, env: dict[str, str] | None = None):
        self.folder = folder
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]),
                    **(env or {})}
        scheduler_file = folder / "scheduler.json"
        self.scheduler = subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
             "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(scheduler_file), "--idle-timeout", "600"],
            env=self.env, cwd=folder, stdout=subprocess.DEVNULL, stderr=open(folder / "scheduler.log", "w"))
        self.workers: list[subprocess.Popen] = []
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() or not scheduler_file.read_text().strip():
            if self.scheduler.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"dask scheduler did not start: {(folder / 'scheduler.log').read_text()[-2000:]}")
            time.sleep(0.1)
        time.sleep(0.2)  # the file is written in one go, but give the writer a moment
        self.address = json.loads(scheduler_file.read_text())["address"]

    def start_workers(self, n: int, *, wait: bool = True, extra: tuple[str, ...] = ()) -> None:
        """`n` more workers (`extra`: more `dask worker` arguments, e.g. `--resources GPU=1`)."""
        for _ in range(n):
            log_file = open(self.folder / f"worker-{len(self.workers)}.log", "w")
            self.workers.append(subprocess.Popen(
                [sys.executable, "-m", "dask", "worker", self.address, "--nthreads", "1", "--no-nanny",
                 "--no-dashboard", "--host", "127.0.0.1", "--death-timeout", "60", *extra],
                env=self.env, cwd=self.folder, stdout=subprocess.DEVNULL, stderr=log_file))
        if wait:
            self.wait_for_workers(len(self.alive()))

    def alive(self) -> list[subprocess.Popen]:
        return [w for w in self.workers if w.poll() is None]

    def wait_for_workers(self, n: int) -> None:
        import distributed

        with distributed.Client(self.address, timeout="30s") as client:
            client.wait_for_workers(n, timeout=90)

    def kill_worker(self, worker: subprocess.Popen) -> None:
        worker.send_signal(signal.SIGKILL)
        worker.wait(timeout=30)

    def close(self) -> None:
        """Workers first (a worker whose scheduler is gone waits to reconnect), then the scheduler."""
        for group in (self.workers, [self.scheduler]):
            for process in group:
                if process.poll() is None:
                    process.terminate()
            for process in group:
                try:
                    process.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(timeout=20)


@pytest.fixture(scope="module")
def dask_processes(tmp_path_factory):
    """A `dask scheduler` with 2 `dask worker` processes (loopback), stopped after the module."""
    cluster = DaskProcesses(tmp_path_factory.mktemp("dask"))
    try:
        cluster.start_workers(2)
        yield cluster
    finally:
        cluster.close()


@pytest.fixture
def new_dask_processes(tmp_path_factory):
    """`start(env=None)`: a `DaskProcesses` of its own (no workers yet), stopped after the test."""
    started: list[DaskProcesses] = []

    def start(env: dict[str, str] | None = None) -> DaskProcesses:
        started.append(DaskProcesses(tmp_path_factory.mktemp("dask"), env=env))
        return started[-1]

    yield start
    for cluster in started:
        cluster.close()


@pytest.fixture
def av2_log_copy(av2_dataroot: Path):
    """`copy(target_root, log_id)`: a writable copy of the shared AV2 log under a new log id."""
    pytest.importorskip("histrackmap.datasets.av2", reason="the AV2 extractor (histrackmap.datasets.av2) is not there yet")

    def copy(target_root: Path, log_id: str, split: str = "val") -> Path:
        return copy_av2_log(av2_dataroot, target_root, log_id, split)

    return copy


@pytest.fixture(scope="module")
def gpu_cluster(tmp_path_factory: pytest.TempPathFactory):
    """(client, GPU worker address, CPU worker address): `dask scheduler` and 2 `dask worker` processes,
    the first started with `--resources GPU=1`."""
    distributed = pytest.importorskip("distributed")
    cluster = DaskProcesses(tmp_path_factory.mktemp("dask"), env={"OMP_NUM_THREADS": "1"})
    try:
        cluster.start_workers(1, wait=False, extra=("--name", "gpu", "--resources", "GPU=1"))
        cluster.start_workers(1, extra=("--name", "cpu"))
        with distributed.Client(cluster.address, timeout="60s") as client:
            by_name = {info["name"]: address for address, info in client.scheduler_info()["workers"].items()}
            yield client, by_name["gpu"], by_name["cpu"]
    finally:
        cluster.close()


# ---- headless Chromium for the report page tests (test_report_page, test_city_page) ----------------
CHROMIUM = os.environ.get("HISTRACKMAP_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("HISTRACKMAP_CHROMEDRIVER", "/usr/bin/chromedriver")
HOW_TO = ("the browser tests need Debian's chromium and chromium-driver (apt-get install chromium chromium-driver) "
          "and selenium (pip install -r requirements.txt)")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--window-size=1280,1000")


@pytest.fixture(scope="module")
def browser():
    webdriver = pytest.importorskip("selenium.webdriver", reason=HOW_TO)
    from selenium.webdriver.chrome.service import Service

    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        pytest.skip(HOW_TO)
    os.environ.setdefault("SE_OFFLINE", "true")  # Selenium Manager must never fetch a driver
    profile = tempfile.mkdtemp(prefix="histrackmap-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS + (f"--user-data-dir={profile}",):
        options.add_argument(flag)
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
