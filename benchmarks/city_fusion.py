"""Does fusion help? Every demo scene of a location (nuScenes boston-seaport: 12 train + 4 val
scenes; AV2 WDC: its train and val logs) fused into one city map, per predictor.

    .venv/bin/python benchmarks/city_fusion.py [--predictors simulate histrackmap] [--datasets nuscenes av2]
        [--noise-level 1] [--cache DIR] [--out DIR] [--json FILE]

(`make build-city-maps`.) Predictors: `simulate` at its default noise (level 1, no track ids: the
history-map tracker assigns them) and `histrackmap`, the shipped demo networks (trained on the
demo train split: on its scenes the network has seen the data). Per location and predictor:
- the city's G-mAP (paper protocol, city GT) and GlobalMapNet's GAP (`GMN_mGAP`, on its own GT
  map) over the city and by drive count (areas driven 1, 2-3, 4+ times);
- fused vs single, on the area scenes share: per scene, its own map alone (folded as a city of
  one) against the fused city map, both cut to the city GT elements inside that scene's driven
  area that 2+ scenes drove (G-mAP there); and the same against the best single scene, on the
  scene where the single map scores best.
The city outputs (GeoParquet, GeoPackage, PNG) are copied to OUT/<predictor>/<dataset>-<location>/.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SPLITS = ("train", "val")


def predict_choice(predictor: str, noise: int):  # noqa: ANN201 - pipelines.cli.predictor.PredictChoice
    from histrackmap.types import Roi
    from pipelines.cli.predictor import predict_config

    args = argparse.Namespace(predictor=predictor, predictions=None, checkpoint=None, dataset="demo", tracker=None,
                              device="cpu", noise_level=noise, simulate_seed=0, simulate_track_ids=False, roi=Roi(),
                              max_missed_frames=0, trust_pickle=False)
    return predict_config(args, ("av2", "nuscenes"))


def _run_split(store, executor, demo, split: str, choice, predictor: str, datasets: tuple[str, ...],  # noqa: ANN001
               out: dict) -> None:
    from histrackmap.types import Roi
    from pipelines.dag import RunPlan, run_plan
    from pipelines.stages.city import city_stage_config
    from pipelines.stages.demo_data import demo_datasets
    from pipelines.stages.evaluate import EvaluateConfig
    from pipelines.stages.merge import MergeStageConfig
    from pipelines.stages.report import ReportConfig

    refs = tuple(d for d in demo_datasets(demo, split) if d.dataset in datasets)
    plan = RunPlan(datasets=refs, predict=choice.config, predict_by_dataset=choice.by_dataset,
                   merge=MergeStageConfig(), evaluate=EvaluateConfig(),
                   report=ReportConfig(predictor=predictor, splits=tuple((d.dataset, d.split) for d in refs)),
                   city=city_stage_config(Roi()))
    result = run_plan(plan, store, executor, progress=False)
    for failure in result.failures:
        sys.stderr.write(f"{failure.scene_id} {failure.stage}: {failure.message[:200]}\n")
    for s in result.scenes:
        if s.failure is None:
            out.setdefault((s.scene.dataset, s.scene.location), []).append(
                (s.scene.scene_id, tuple(s.refs[k] for k in ("extract", "gap", "merge"))))


def scene_refs(cache: Path, predictor: str, noise: int, datasets: tuple[str, ...]) -> dict[tuple[str, str], list]:
    """(dataset, location) -> [(scene id, (extract, gap, merge) refs)] over the demo's train and val."""
    from pipelines.cache import ArtifactStore
    from pipelines.executor import open_executor
    from pipelines.stages.demo_data import run_demo_data

    store = ArtifactStore(cache)
    demo = run_demo_data(store, 0)
    choice = predict_choice(predictor, noise)
    out: dict[tuple[str, str], list] = {}
    try:
        with open_executor("local", workers=2) as executor:
            for split in SPLITS:
                _run_split(store, executor, demo, split, choice, predictor, datasets, out)
    except TimeoutError:  # the local cluster may time out closing on a loaded machine: the results are in
        if not out:
            raise
    return out


def _fold(store, dataset: str, location: str, members: list, config):  # noqa: ANN001, ANN202
    from pipelines.stages.city import CityTask

    task = CityTask(store=store, dataset=dataset, location=location, scene_ids=tuple(s for s, _ in members),
                    config=config)
    return task.run(*[r for _, three in members for r in three])


def variant_config(variant: str):  # noqa: ANN201 - CityStageConfig
    """`splice:score[:absorb]`, e.g. `replace:length` (GlobalMapNet's builder) or `mean:evidence:absorb`."""
    import dataclasses

    from histrackmap.types import Roi
    from pipelines.stages.city import city_stage_config

    splice, score, *rest = variant.split(":")
    config = city_stage_config(Roi())
    return dataclasses.replace(config, city=dataclasses.replace(config.city, splice=splice, score=score,
                                                                absorb="absorb" in rest))


def location_figures(store, dataset: str, location: str, members: list, config) -> dict:  # noqa: ANN001
    import numpy as np
    import shapely

    from histrackmap.city.gt import CityGT
    from histrackmap.city.metrics import _samples, city_metrics
    from histrackmap.city.region import drive_counts
    from histrackmap.city.state import CityMap
    from histrackmap.city.table import GT_FILE, city_paths, read_city, read_gt
    from histrackmap.metrics.config import MetricsConfig

    ref = _fold(store, dataset, location, members, config)
    summary = json.loads(ref.file("city_metrics.json").read_text())["metrics"]
    city = read_city(*city_paths(ref.path))
    gt = read_gt(Path(ref.path) / GT_FILE)
    areas = [s.area for s in city.scenes]
    keys = ("GmAP", "GMN_mGAP", "n_gt_ped", "n_gt_div", "n_gt_bou")
    figures: dict = {"scenes": len(members), "city_ref": ref.path,
                     "all": {k: summary["all"].get(k) for k in keys},
                     "by_drives": {b: {k: summary["by_drives"][b].get(k) for k in keys} for b in ("1", "2-3", "4+")},
                     "per_scene": []}
    samples = [_samples([e.geometry], e.class_id == 0)[0] for e in gt.elements]
    gt_counts = {e.gt_id: int(np.sort(drive_counts(areas, s))[len(s) // 2]) for e, s in zip(gt.elements, samples)}
    for scene in city.scenes:
        three = dict(members)[scene.scene_id]
        single = read_city(*city_paths(_fold(store, dataset, location, [(scene.scene_id, three)], config).path))
        shapely.prepare(scene.area)

        def inside(geometry, area=scene.area) -> bool:  # noqa: ANN001
            points = _samples([geometry], geometry.geom_type == "Polygon")[0]
            return bool(np.mean(shapely.intersects_xy(area, points[:, 0], points[:, 1])) >= 0.5)

        shared_gt = [e for e in gt.elements if gt_counts[e.gt_id] >= 2 and inside(e.geometry)]
        if not shared_gt:
            continue
        sub_gt = CityGT(gt.dataset, gt.location, tuple(shared_gt), gt.next_id)

        def score(m: CityMap, scene=scene, sub_gt=sub_gt, inside=inside) -> float | None:  # noqa: ANN001
            kept = tuple(e for e in m.elements if inside(e.geometry()))
            return city_metrics(CityMap(m.dataset, m.location, m.frame, kept, (scene,), m.next_id), sub_gt,
                                MetricsConfig())["all"]["GmAP"]

        figures["per_scene"].append({"scene": scene.scene_id, "n_shared_gt": len(shared_gt),
                                     "single": score(single), "fused": score(city)})
    rows = [r for r in figures["per_scene"] if r["single"] is not None and r["fused"] is not None]
    if rows:
        best = max(rows, key=lambda r: r["single"])
        figures["shared"] = {
            "n_scenes": len(rows), "mean_single": float(np.mean([r["single"] for r in rows])),
            "mean_fused": float(np.mean([r["fused"] for r in rows])),
            "fused_beats_single_in": sum(r["fused"] > r["single"] for r in rows),
            "fused_ties_single_in": sum(r["fused"] == r["single"] for r in rows),
            "best_single_scene": best["scene"], "best_single": best["single"], "fused_on_best_scene": best["fused"]}
    return figures


def table(results: dict) -> str:
    def f(value) -> str:  # noqa: ANN001
        return "-" if value is None else f"{value:.3f}"

    lines = ["| predictor, builder | city | scenes | G-mAP all / 1 / 2-3 / 4+ | GMN mGAP all / 1 / 2-3 / 4+ "
             "| shared area: mean single -> fused (fused better in) | best single -> fused there |",
             "|---|---|---|---|---|---|---|"]
    for predictor, cities in results.items():
        for key, c in cities.items():
            drives = c["by_drives"]
            gmap = " / ".join(f(v) for v in [c["all"]["GmAP"]] + [drives[b]["GmAP"] for b in ("1", "2-3", "4+")])
            gmn = " / ".join(f(v) for v in [c["all"]["GMN_mGAP"]] + [drives[b]["GMN_mGAP"] for b in ("1", "2-3", "4+")])
            s = c.get("shared")
            shared = "-" if s is None else (f"{f(s['mean_single'])} -> {f(s['mean_fused'])} "
                                            f"({s['fused_beats_single_in']} of {s['n_scenes']}, "
                                            f"{s['fused_ties_single_in']} tied)")
            best = "-" if s is None else f"{f(s['best_single'])} -> {f(s['fused_on_best_scene'])} ({s['best_single_scene']})"
            lines.append(f"| {predictor} | {key} | {c['scenes']} | {gmap} | {gmn} | {shared} | {best} |")
    return "\n".join(lines)


def main() -> None:
    from pipelines.cache import ArtifactStore

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=REPO / ".cache" / "histrackmap")
    parser.add_argument("--predictors", nargs="+", default=["simulate", "histrackmap"],
                        choices=("simulate", "histrackmap"))
    parser.add_argument("--datasets", nargs="+", default=["nuscenes", "av2"], choices=("nuscenes", "av2"))
    parser.add_argument("--noise-level", type=int, default=1, choices=(0, 1, 2, 3))
    parser.add_argument("--variants", nargs="+", default=["replace:length"],
                        help="city builders to compare, splice:score[:absorb] (CityConfig.splice, .score, .absorb); "
                             "default: %(default)s")
    parser.add_argument("--out", type=Path, default=None, help="copy each city's outputs here")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results: dict = {}
    for predictor in args.predictors:
        by_location = scene_refs(args.cache, predictor, args.noise_level, tuple(args.datasets))
        store = ArtifactStore(Path(tempfile.mkdtemp(prefix="city-fusion-")))
        for variant in args.variants:
            name = f"{predictor}, {variant}"
            results[name] = {}
            for (dataset, location), members in sorted(by_location.items()):
                if len(members) < 2:
                    continue
                figures = location_figures(store, dataset, location, members, variant_config(variant))
                city_ref = figures.pop("city_ref")
                if args.out is not None:
                    target = args.out / predictor / variant.replace(":", "-") / f"{dataset}-{location}"
                    shutil.rmtree(target, ignore_errors=True)
                    shutil.copytree(city_ref, target)
                results[name][f"{dataset}-{location}"] = figures
    text = table(results)
    sys.stdout.write(text + "\n")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"noise_level": args.noise_level, "results": results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
