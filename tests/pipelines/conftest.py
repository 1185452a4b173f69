"""Fixtures of the pipeline tests: a small generated nuScenes dataroot, AV2 log copies, a LocalCluster."""

from __future__ import annotations

import logging
import math
import shutil
from pathlib import Path

import pytest

T0_US = 1_533_000_000_000_000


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
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=logging.ERROR) as cluster, distributed.Client(cluster) as client:
        yield client


@pytest.fixture
def av2_log_copy(av2_dataroot: Path):
    """`copy(target_root, log_id)`: a writable copy of the shared AV2 log under a new log id."""
    pytest.importorskip("histrackmap.datasets.av2", reason="the AV2 extractor (histrackmap.datasets.av2) is not there yet")

    def copy(target_root: Path, log_id: str, split: str = "val") -> Path:
        return copy_av2_log(av2_dataroot, target_root, log_id, split)

    return copy
