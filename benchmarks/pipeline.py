"""The main job at the size of nuScenes val: cold with 1 and 2 workers, warm rerun, per stage.

    .venv/bin/python benchmarks/pipeline.py [--scenes 150] [--keyframes 40] [--workers 1 2] [--json FILE]

1. A nuScenes-format dataroot of `--scenes` scenes x `--keyframes` keyframes (the official val
   scene names; 150 x 40 is the size of nuScenes val), written once by the project's generator
   (`histrackmap.synthetic.demo.write_nuscenes_demo`, camera images included) into `--data` and
   reused while its marker says the same size and generator code.
2. For each worker count: the main job (index .. report, predictor simulate, a LocalCluster of
   that many single-threaded workers) cold on an empty cache, then (last count) the warm rerun on
   the same cache. Wall time of `run_plan` (the cluster's start reported apart), ms per keyframe
   per core, the speed-up of 2 workers over 1, per stage the mean compute seconds per scene (the
   manifests' wall time), peak RSS of each worker, cache bytes per scene per stage.
   With `--predictors ... histrackmap` (default) also the main job with the shipped nuScenes network
   (cold, last worker count, its own cache) and its ms per keyframe per core over the simulator's.
3. Graph construction (`build_graph`) for 1,000 scenes, and `extract_scene` alone in one process
   (tables and map loaded once: the extraction benchmark's figure on this dataroot).

Goals (issue 12, 23): end to end <= 15 ms per keyframe per core, with the network <= 2x that; warm rerun <= 5 % of cold; 2
workers >= 1.8x one; graph of 1,000 scenes <= 2 s; the generator <= 5 min for 150 scenes on 2
processes. The machine's load (`os.getloadavg`) is printed with each figure: on a shared machine
compare only figures measured under similar load.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

GOALS = {"ms_per_keyframe_per_core": 15.0, "warm_fraction_of_cold": 0.05, "speedup_2_over_1": 1.8,
         "graph_1000_scenes_s": 2.0, "generator_150_scenes_s": 300.0, "network_over_simulate": 2.0}


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def dataroot(folder: Path, n_scenes: int, n_keyframes: int, workers: int) -> tuple[Path, dict]:
    """The cached generated dataroot (written when its marker differs); returns it and the marker."""
    from nuscenes.utils.splits import val

    from histrackmap.synthetic.demo import DemoConfig, write_nuscenes_demo
    from pipelines.codedigest import stage_code_digest

    if n_scenes > len(val):
        raise SystemExit(f"--scenes {n_scenes}: nuScenes val has {len(val)} scene names")
    marker = {"scenes": n_scenes, "keyframes": n_keyframes, "generator": stage_code_digest("pipelines.stages.demo_data")}
    root = folder / f"nuscenes-val-{n_scenes}x{n_keyframes}"
    marker_file = root / "benchmark.json"
    if marker_file.is_file():
        recorded = json.loads(marker_file.read_text())
        if recorded.get("marker") == marker:
            return root, recorded
    if root.exists():
        shutil.rmtree(root)
    started, before = time.perf_counter(), load()
    config = DemoConfig(nuscenes_keyframes=n_keyframes)
    write_nuscenes_demo(root / "data", 0, config, tuple(sorted(val)[:n_scenes]), workers=workers)
    record = {"marker": marker, "generator_s": round(time.perf_counter() - started, 1), "generator_workers": workers,
              "load_before": before, "load_after": load()}
    marker_file.write_text(json.dumps(record, indent=1))
    return root, record


def plan_for(root: Path, predictor: str = "simulate"):  # noqa: ANN201 - RunPlan
    """The main job's plan on the dataroot: `predictor` simulate (the seeded simulator) or histrackmap
    (the shipped demo nuScenes network, on the CPU)."""
    from histrackmap.predictors.simulate import noise_level
    from histrackmap.tracking import TrackerConfig
    from pipelines.dag import RunPlan
    from pipelines.stages.common import DatasetRef
    from pipelines.stages.evaluate import EvaluateConfig
    from pipelines.stages.merge import MergeStageConfig
    from pipelines.stages.predict import FileRef, PredictConfig
    from pipelines.stages.report import ReportConfig

    if predictor == "histrackmap":
        from histrackmap.model.shipped import demo_checkpoint

        predict = PredictConfig("histrackmap", checkpoint=FileRef.of_checkpoint(demo_checkpoint("nuscenes")),
                                tracker=TrackerConfig())
    else:
        predict = PredictConfig("simulate", simulate=noise_level(1, emit_track_ids=False), tracker=TrackerConfig())
    return RunPlan(datasets=(DatasetRef("nuscenes", str(root / "data"), "val"),), predict=predict,
                   merge=MergeStageConfig(), evaluate=EvaluateConfig(),
                   report=ReportConfig(predictor=predictor, splits=(("nuscenes", "val"),)))


def peak_rss_mib(client) -> dict[str, float]:  # noqa: ANN001 - distributed.Client
    def rss() -> float:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    return {address.rsplit(":", 1)[-1]: round(value, 1) for address, value in client.run(rss).items()}


def worker_cpu_s(client) -> float:  # noqa: ANN001 - distributed.Client
    """CPU seconds (user + system) the workers have used since they started (their imports included):
    on a shared machine the figure that the other processes' load does not inflate as it does the wall time."""
    def cpu() -> float:
        import resource

        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime + usage.ru_stime

    return float(sum(client.run(cpu).values()))


def cache_bytes(cache: Path) -> dict[str, int]:
    sizes: dict[str, int] = defaultdict(int)
    for path in cache.rglob("*"):
        if path.is_file():
            sizes[path.relative_to(cache).parts[0]] += path.stat().st_size
    return dict(sorted(sizes.items()))


def timed_run(root: Path, cache: Path, workers: int, *, warm: bool = False, predictor: str = "simulate") -> dict:
    from distributed import Client

    from pipelines.cache import ArtifactStore
    from pipelines.dag import run_plan
    from pipelines.executor import DistributedExecutor, exit_without_teardown_plugin, local_cluster

    started = time.perf_counter()
    # the main job's own cluster: its workers exit without tearing torch down and get 20 s to (a loaded
    # machine made distributed's plain LocalCluster time out killing them, which ended the benchmark)
    with local_cluster(workers) as cluster, Client(cluster) as client:
        client.register_plugin(exit_without_teardown_plugin(), name="histrackmap-exit-without-teardown")
        cluster_s = time.perf_counter() - started
        before = load()
        result = run_plan(plan_for(root, predictor), ArtifactStore(cache), DistributedExecutor(client), progress=False)
        wall = result.wall_s
        rss = peak_rss_mib(client)
        cpu_s = worker_cpu_s(client)
    if not result.ok:
        raise SystemExit(f"the run failed: {[f.describe() for f in result.failures[:3]]}")
    n_scenes = len(result.scenes)
    frames = sum(s.refs["extract"].meta["n_frames"] for s in result.scenes)
    per_stage: dict[str, float] = defaultdict(float)
    task_s: dict[str, float] = defaultdict(float)
    for scene in result.scenes:
        for stage, ref in scene.refs.items():
            per_stage[stage] += ref.wall_s / n_scenes
            task_s[stage] += ref.task_s / n_scenes
    out = {"predictor": predictor, "workers": workers, "warm": warm, "wall_s": round(wall, 2),
           "cluster_start_s": round(cluster_s, 2),
           "scenes": n_scenes, "keyframes": frames, "executed": result.executed,
           "ms_per_keyframe_per_core": round(1e3 * wall * workers / frames, 2),
           "worker_cpu_ms_per_keyframe": round(1e3 * cpu_s / frames, 2),
           "load_before": before, "load_after": load(), "peak_rss_mib_per_worker": rss}
    if not warm:
        out["compute_s_per_scene"] = {k: round(v, 4) for k, v in sorted(per_stage.items())}
        out["report_s"] = round(result.report.wall_s, 2)
        out["report_html_bytes"] = result.report.file("report.html").stat().st_size
        out["cache_bytes_per_scene"] = {k: v // n_scenes for k, v in cache_bytes(cache).items()}
    else:
        out["task_s_per_scene"] = {k: round(v, 4) for k, v in sorted(task_s.items())}
    return out


def extract_in_process(root: Path, n_scenes: int = 10) -> dict:
    """`extract_scene` alone on this dataroot (the extraction benchmark's figure, tables and map
    loaded once first), against which the extract stage's per-scene time compares."""
    from histrackmap.datasets import nuscenes
    from histrackmap.datasets.base import ExtractConfig

    config = ExtractConfig()
    scenes = nuscenes.list_scenes(root / "data", "val", config)[:n_scenes]
    started = time.perf_counter()
    nuscenes.extract_scene(root / "data", scenes[0], "val", config)
    first_s = time.perf_counter() - started
    started, frames = time.perf_counter(), 0
    for scene in scenes:
        frames += nuscenes.extract_scene(root / "data", scene, "val", config).frames.num_rows
    seconds = time.perf_counter() - started
    return {"scenes": len(scenes), "ms_per_keyframe": round(1e3 * seconds / frames, 2),
            "s_per_scene": round(seconds / len(scenes), 4), "first_scene_s_with_loading": round(first_s, 2),
            "load": load()}


def graph_seconds(root: Path, n_scenes: int = 1000) -> float:
    """`build_graph` for `n_scenes` scene records (no dataset needed: the graph is only built)."""
    from pipelines.cache import ArtifactStore
    from pipelines.dag import build_graph
    from pipelines.stages.common import SceneRecord

    scenes = [SceneRecord("nuscenes", f"scene-{i:04d}", "boston-seaport", 40, ("v1.0-trainval/scene.json",))
              for i in range(n_scenes)]
    plan = plan_for(root)
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        graph, _ = build_graph(plan, ArtifactStore(folder), scenes)
        seconds = time.perf_counter() - started
    assert len(graph) == 6 * n_scenes + 1
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--keyframes", type=int, default=40)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--data", type=Path, default=REPO / ".cache" / "benchmarks",
                        help="where the generated dataroot is kept between runs (default: %(default)s)")
    parser.add_argument("--generator-workers", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--predictors", nargs="+", choices=("simulate", "histrackmap"),
                        default=["simulate", "histrackmap"],
                        help="histrackmap: also the main job with the shipped network, cold, on the last worker "
                             "count (goal: at most 2x the simulator's ms per keyframe per core)")
    args = parser.parse_args(argv)
    report: dict = {"cpus": os.cpu_count(), "load_at_start": load()}
    root, generated = dataroot(args.data, args.scenes, args.keyframes, args.generator_workers)
    report["dataroot"] = generated
    print(f"dataroot: {args.scenes} scenes x {args.keyframes} keyframes, written in {generated['generator_s']} s on "
          f"{generated['generator_workers']} processes (load {generated['load_before']})", file=sys.stderr)
    report["graph_1000_scenes_s"] = round(graph_seconds(root), 3)
    report["extract_scene_in_process"] = extract_in_process(root)
    runs = []
    with tempfile.TemporaryDirectory(prefix="histrackmap-bench-") as folder:
        for workers in args.workers:
            cache = Path(folder) / f"cache-{workers}"
            runs.append(timed_run(root, cache, workers))
            print(f"cold, {workers} worker(s): {runs[-1]['wall_s']} s, {runs[-1]['ms_per_keyframe_per_core']} ms per "
                  f"keyframe per core, {runs[-1]['worker_cpu_ms_per_keyframe']} ms of worker CPU "
                  f"(load {runs[-1]['load_before']})", file=sys.stderr)
        runs.append(timed_run(root, cache, args.workers[-1], warm=True))
        if "histrackmap" in args.predictors:
            workers = args.workers[-1]
            runs.append(timed_run(root, Path(folder) / "cache-network", workers, predictor="histrackmap"))
            print(f"cold with the network, {workers} worker(s): {runs[-1]['wall_s']} s, "
                  f"{runs[-1]['ms_per_keyframe_per_core']} ms per keyframe per core, "
                  f"{runs[-1]['worker_cpu_ms_per_keyframe']} ms of worker CPU (load {runs[-1]['load_before']})",
                  file=sys.stderr)
            simulated = next(r for r in runs if r["workers"] == workers and not r["warm"] and r["predictor"] == "simulate")
            report["network_over_simulate"] = round(runs[-1]["ms_per_keyframe_per_core"]
                                                    / simulated["ms_per_keyframe_per_core"], 2)
            report["network_over_simulate_cpu"] = round(runs[-1]["worker_cpu_ms_per_keyframe"]
                                                        / simulated["worker_cpu_ms_per_keyframe"], 2)
    report["runs"] = runs
    cold = {r["workers"]: r["wall_s"] for r in runs if not r["warm"] and r["predictor"] == "simulate"}
    warm_run = next(r for r in runs if r["warm"])
    report["warm_fraction_of_cold"] = round(warm_run["wall_s"] / cold[args.workers[-1]], 4)
    if 1 in cold and 2 in cold:
        report["speedup_2_over_1"] = round(cold[1] / cold[2], 2)
    report["goals"] = GOALS
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
