"""Extraction speed: ms per keyframe and peak RSS (a benchmark, not a test).

    .venv/bin/python benchmarks/extract.py [--dataset av2|nuscenes|all] [--repeat N]

AV2: the shared log (`../shared/data/av2`), whole `extract_scene` (map load, per-log preparation,
keyframes, tables) divided by its keyframes; also the per-keyframe map query alone. Target: at most
10 ms per AV2 keyframe on one core (MapTracker's own extractor: about 44 ms on this log).

Each dataset has its own `bench_<dataset>` function returning a dict of figures; `main` prints them.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

# one core: keep numeric libraries single-threaded
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
sys.path.insert(0, str(REPO))


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def bench_av2(dataroot: Path = SHARED / "data" / "av2", repeat: int = 5) -> dict[str, float] | None:
    """Best of `repeat` runs of `extract_scene` on every log of the `val` folder."""
    from histrackmap.datasets import av2
    from histrackmap.datasets.av2_log import Av2Log, select_keyframes
    from histrackmap.datasets.av2_map import Av2LogMap
    from histrackmap.datasets.base import ExtractConfig

    if not (dataroot / "sensor" / "val").is_dir():
        print(f"av2: {dataroot}/sensor/val not found, skipped")
        return None
    config = ExtractConfig()
    scenes = av2.list_scenes(dataroot, "val", config)
    best_scene, best_query, frames = float("inf"), float("inf"), 0
    for _ in range(repeat):
        total, query, frames = 0.0, 0.0, 0
        for scene in scenes:
            start = time.perf_counter()
            extracted = av2.extract_scene(dataroot, scene, "val", config)
            total += time.perf_counter() - start
            frames += extracted.frames.num_rows
            # the per-keyframe map query alone (log map prepared outside the timing)
            log = Av2Log(dataroot, "val", scene.scene_id)
            keyframes = select_keyframes(log, interval=config.av2_interval, camera_sync_ns=config.av2_camera_sync_ns)
            poses = log.city_SE3_ego(keyframes.timestamps_ns)
            log_map = Av2LogMap.from_static_map(log.load_map())
            start = time.perf_counter()
            for pose in poses:
                log_map.extract(pose, config.roi)
            query += time.perf_counter() - start
        best_scene, best_query = min(best_scene, total), min(best_query, query)
    return {"logs": len(scenes), "keyframes": frames,
            "ms_per_keyframe": 1e3 * best_scene / frames, "query_ms_per_keyframe": 1e3 * best_query / frames}


def _generated_nuscenes_root(folder: Path) -> Path:
    """Ten 40-keyframe scenes on a 1.2 km six-lane road with a crossing every 60 m (val scene names)."""
    from histrackmap.synthetic.nuscenes_straight_road import StraightRoad, straight_road_dataset
    from histrackmap.synthetic.nuscenes_writer import write_nuscenes_dataroot

    road = StraightRoad(length_m=1200.0, lanes_per_direction=3, crossing_s_m=tuple(float(s) for s in range(100, 1100, 60)))
    names = ("scene-0003", "scene-0012", "scene-0013", "scene-0014", "scene-0015", "scene-0016", "scene-0017",
             "scene-0018", "scene-0103", "scene-0916")
    scenes = tuple(road.scene(name, start_s_m=60.0 + 90.0 * i, lane_t_m=1.75 + 3.5 * (i % 3) - 7.0 * (i % 2),
                              speed_mps=8.0 + i % 5, n_keyframes=40, start_timestamp_us=1_533_000_000_000_000 + 10**8 * i)
                   for i, name in enumerate(names))
    return write_nuscenes_dataroot(folder / "nuscenes", straight_road_dataset(road, scenes, version="v1.0-trainval"))


def bench_nuscenes(dataroot: Path | None = None, split: str = "val", repeat: int = 5) -> dict[str, float] | None:
    """Best of `repeat` runs of `extract_scene` over the split's scenes, devkit tables and map layers
    already loaded (they are cached per process); the first run, which loads them, reported apart.
    Without `dataroot`, a generated one (`_generated_nuscenes_root`) in a temporary folder."""
    import tempfile

    from histrackmap.datasets import nuscenes
    from histrackmap.datasets.base import ExtractConfig

    with tempfile.TemporaryDirectory() as tmp:
        if dataroot is None:
            start = time.perf_counter()
            dataroot = _generated_nuscenes_root(Path(tmp))
            print(f"nuscenes: generated dataroot written in {time.perf_counter() - start:.2f} s")
        config = ExtractConfig()
        start = time.perf_counter()
        scenes = nuscenes.list_scenes(dataroot, split, config)
        first = nuscenes.extract_scene(dataroot, scenes[0], split, config)
        cold_s = time.perf_counter() - start
        best, frames, instances = float("inf"), 0, 0
        for _ in range(repeat):
            total, frames, instances = 0.0, 0, 0
            for scene in scenes:
                start = time.perf_counter()
                extracted = nuscenes.extract_scene(dataroot, scene, split, config)
                total += time.perf_counter() - start
                frames += extracted.frames.num_rows
                instances += extracted.gt_instances.num_rows
            best = min(best, total)
    return {"scenes": len(scenes), "keyframes": frames, "instances_per_keyframe": instances / frames,
            "ms_per_keyframe": 1e3 * best / frames, "first_scene_ms": 1e3 * cold_s,
            "first_scene_keyframes": first.frames.num_rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", choices=("av2", "nuscenes", "all"), default="all")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--nuscenes-dataroot", type=Path, default=None,
                        help="a nuScenes dataroot to time (default: a generated one)")
    parser.add_argument("--nuscenes-split", default="val")
    args = parser.parse_args(argv)
    if args.dataset in ("av2", "all"):
        result = bench_av2(repeat=args.repeat)
        if result:
            print(f"av2: {result['ms_per_keyframe']:.2f} ms per keyframe (extract_scene, {result['keyframes']} "
                  f"keyframes of {result['logs']} log(s), best of {args.repeat}); map query alone "
                  f"{result['query_ms_per_keyframe']:.2f} ms per keyframe; target <= 10 ms")
    if args.dataset in ("nuscenes", "all"):
        result = bench_nuscenes(args.nuscenes_dataroot, args.nuscenes_split, repeat=args.repeat)
        if result:
            print(f"nuscenes: {result['ms_per_keyframe']:.2f} ms per keyframe (extract_scene, {result['keyframes']} "
                  f"keyframes of {result['scenes']} scene(s), {result['instances_per_keyframe']:.1f} instances per "
                  f"keyframe, best of {args.repeat}); first scene incl. loading tables and map "
                  f"{result['first_scene_ms']:.0f} ms for {result['first_scene_keyframes']} keyframes")
    print(f"peak RSS: {peak_rss_mib():.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
