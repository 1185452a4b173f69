"""City maps at the size of nuScenes val: one location, 150 scenes x 40 keyframes, after the per-scene stages.

    .venv/bin/python benchmarks/city.py [--scenes 150] [--keyframes 40] [--data DIR] [--json FILE]

1. The dataroot of benchmarks/pipeline.py (`dataroot`: the project's generator, one world, written
   once into `--data` and reused), the per-scene stages run once on it (simulate predictor at its
   default noise level 1, the `gap` stage included; a LocalCluster of 2 workers), cached.
2. Cold: the city task of the location over the first N - 1 scenes (every `city_fold` step and the
   score), in a fresh child process on an empty city cache: wall time and the child's peak RSS.
3. Incremental: the N-th scene added (a later scene: one fold step and the score), same child
   process kind: wall time as a fraction of the cold figure; the fold steps computed are counted.
Goals (issue 17): cold <= 60 s on 2 cores, peak RSS <= 2 GiB, the added scene <= 5 % of cold.
The machine's load is printed with each figure: compare only figures measured under similar load.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

GOALS = {"cold_s": 60.0, "peak_rss_mib": 2048.0, "added_scene_fraction": 0.05}


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def scene_stages(root: Path, cache: Path, n_scenes: int) -> Path:
    """Run index .. gap (and the report) once with city maps on; returns the run.json of the run."""
    from distributed import Client, LocalCluster

    from pipeline import plan_for
    from pipelines.cache import ArtifactStore
    from pipelines.dag import run_plan
    from pipelines.executor import DistributedExecutor
    from pipelines.outputs import write_build_outputs
    from pipelines.stages.city import city_stage_config
    from histrackmap.types import Roi
    import dataclasses

    plan = dataclasses.replace(plan_for(root), city=city_stage_config(Roi()))
    out = cache.parent / "city-out"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=40) as cluster, \
            Client(cluster) as client:
        result = run_plan(plan, ArtifactStore(cache), DistributedExecutor(client), progress=False)
    write_build_outputs(result, out, command="benchmarks/city.py")
    return out / "run.json"


def child(run_json: Path, cache: Path, city_cache: Path, n_scenes: int) -> dict:
    """In this (fresh) process: the location's city task over its first `n_scenes` scenes in time
    order, on `city_cache` (the scene artifacts read from `cache`); wall time, peak RSS, steps computed."""
    import resource

    from pipelines.cache import ArtifactStore
    from pipelines.stages.city import CityTask, city_stage_config, scene_start_ns
    from histrackmap.types import Roi

    run = json.loads(run_json.read_text())
    scenes = run["artifacts"]["scenes"]
    store = ArtifactStore(cache)
    triples = []
    for scene in scenes:
        keys = scene["keys"]
        triples.append((scene["scene_id"], [store.lookup(stage, keys[stage]) for stage in ("extract", "gap", "merge")]))
    triples.sort(key=lambda t: scene_start_ns(t[1][0]))
    triples = triples[:n_scenes]
    city_store = ArtifactStore(city_cache)
    location = triples[0][1][0].meta.get("location", "")
    task = CityTask(store=city_store, dataset="nuscenes", location=location, scene_ids=tuple(t[0] for t in triples),
                    config=city_stage_config(Roi()))
    _warm_up()  # a Dask worker has the modules imported and the kernels compiled before its first task
    before = len(list((city_cache / "city_fold").glob("*/*/manifest.json"))) if (city_cache / "city_fold").exists() else 0
    started = time.perf_counter()
    ref = task.run(*[r for _, refs in triples for r in refs])
    wall = time.perf_counter() - started
    after = len(list((city_cache / "city_fold").glob("*/*/manifest.json")))
    return {"scenes": len(triples), "wall_s": round(wall, 2), "peak_rss_mib": round(resource.getrusage(
        resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1), "fold_steps_computed": after - before,
        "GmAP": ref.meta.get("GmAP"), "GMN_mGAP": ref.meta.get("GMN_mGAP"), "load": load()}


def _warm_up() -> None:
    """Import what the city task uses and compile its numba kernels on a two-element city."""
    import numpy as np
    import shapely

    from histrackmap.city.gt import CityGT, GtElement
    from histrackmap.city.metrics import city_metrics
    from histrackmap.city.state import CityElement, CityMap, FoldedScene
    from histrackmap.metrics.config import MetricsConfig

    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    ring = np.array([[0.0, 2.0], [4.0, 2.0], [4.0, 6.0], [0.0, 6.0], [0.0, 2.0]])
    city = CityMap("nuscenes", "x", "f", (CityElement(0, 1, line, np.ones(2), 0.5, 1, 0, ("a",)),
                                          CityElement(1, 0, ring, np.ones(5), 0.5, 1, 0, ("a",))),
                   (FoldedScene("a", 0, 1, shapely.box(-30, -15, 30, 15), np.zeros((1, 2))),), 2)
    gt = CityGT("nuscenes", "x", (GtElement(0, 1, shapely.LineString(line), ("a",)),
                                  GtElement(1, 0, shapely.Polygon(ring), ("a",))), 2)
    city_metrics(city, gt, MetricsConfig())


def run_child(run_json: Path, cache: Path, city_cache: Path, n_scenes: int) -> dict:
    command = [sys.executable, __file__, "--child", str(run_json), str(cache), str(city_cache), str(n_scenes)]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--keyframes", type=int, default=40)
    parser.add_argument("--data", type=Path, default=REPO / ".cache" / "benchmarks")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--child", nargs=4, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        run_json, cache, city_cache, n = args.child
        sys.stdout.write(json.dumps(child(Path(run_json), Path(cache), Path(city_cache), int(n))) + "\n")
        return
    from pipeline import dataroot

    root, generated = dataroot(args.data, args.scenes, args.keyframes, 2)
    cache = args.data / f"city-cache-{args.scenes}x{args.keyframes}"
    started = time.perf_counter()
    run_json = scene_stages(root, cache, args.scenes)
    per_scene_s = round(time.perf_counter() - started, 1)
    city_cache = args.data / f"city-only-{args.scenes}x{args.keyframes}"
    shutil.rmtree(city_cache, ignore_errors=True)
    cold = run_child(run_json, cache, city_cache, args.scenes - 1)
    added = run_child(run_json, cache, city_cache, args.scenes)
    figures = {"scenes": args.scenes, "keyframes": args.keyframes, "generator": generated,
               "per_scene_stages_s": per_scene_s, "cold": cold, "added_scene": added,
               "added_scene_fraction": round(added["wall_s"] / cold["wall_s"], 4), "goals": GOALS}
    write_figures(figures, cold["wall_s"], max(cold["peak_rss_mib"], added["peak_rss_mib"]), args.json)


def write_figures(figures: dict, cold_s: float, peak_rss_mib: float, target: Path | None) -> None:
    """Add which of issue 17's scale goals the figures meet, print them, and write them to `target`."""
    figures["met"] = {"cold_s": cold_s <= GOALS["cold_s"], "peak_rss_mib": peak_rss_mib <= GOALS["peak_rss_mib"],
                      "added_scene_fraction": figures["added_scene_fraction"] <= GOALS["added_scene_fraction"]}
    text = json.dumps(figures, indent=1)
    sys.stdout.write(text + "\n")
    if target is not None:
        target.write_text(text + "\n")


if __name__ == "__main__":
    main()
