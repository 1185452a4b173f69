"""Does fusion help? The 16 demo nuScenes scenes (train + val, one location), simulate predictor at
its default noise level, fused into one city map.

    .venv/bin/python benchmarks/city_fusion.py [--cache DIR] [--json FILE]

Figures: city G-mAP of the areas driven once, 2-3 and 4+ times (goal: 2+ above 1); and, per scene,
its own map against the fused map on the GT it shares with other scenes (the GT elements inside
its driven area that 2+ scenes drove; each map's elements there): goal, the fused map beats the
best single scene there.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def scene_refs(cache: Path) -> list:
    """(extract, gap, merge) refs of every demo nuScenes scene of train and val (stages run as needed)."""
    from histrackmap.predictors.simulate import noise_level
    from histrackmap.tracking import TrackerConfig
    from histrackmap.types import Roi
    from pipelines.cache import ArtifactStore
    from pipelines.dag import RunPlan, run_plan
    from pipelines.executor import open_executor
    from pipelines.stages.city import city_stage_config
    from pipelines.stages.demo_data import demo_datasets, run_demo_data
    from pipelines.stages.evaluate import EvaluateConfig
    from pipelines.stages.merge import MergeStageConfig
    from pipelines.stages.predict import PredictConfig
    from pipelines.stages.report import ReportConfig

    store = ArtifactStore(cache)
    demo = run_demo_data(store, 0)
    predict = PredictConfig("simulate", simulate=noise_level(1, emit_track_ids=False), tracker=TrackerConfig())
    refs = []
    for split in ("train", "val"):
        dataset = [d for d in demo_datasets(demo, split) if d.dataset == "nuscenes"]
        plan = RunPlan(datasets=tuple(dataset), predict=predict, merge=MergeStageConfig(), evaluate=EvaluateConfig(),
                       report=ReportConfig(predictor="simulate", splits=(("nuscenes", split),)),
                       city=city_stage_config(Roi()))
        with open_executor("local", workers=2) as executor:
            result = run_plan(plan, store, executor, progress=False)
        refs += [(s.scene.scene_id, s.scene.location, [s.refs[k] for k in ("extract", "gap", "merge")])
                 for s in result.scenes if s.failure is None]
    return refs


def main() -> None:
    import numpy as np
    import shapely

    from histrackmap.city.gt import CityGT
    from histrackmap.city.metrics import _samples, city_metrics
    from histrackmap.city.region import drive_counts
    from histrackmap.city.state import CityMap
    from histrackmap.city.table import GT_FILE, city_paths, read_city, read_gt
    from histrackmap.metrics.config import MetricsConfig
    from histrackmap.types import Roi
    from pipelines.cache import ArtifactStore
    from pipelines.stages.city import CityTask, city_stage_config

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=REPO / ".cache" / "histrackmap")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    refs = scene_refs(args.cache)
    locations = {loc for _, loc, _ in refs}
    if len(locations) != 1:
        raise SystemExit(f"expected one location, got {sorted(locations)}")
    store = ArtifactStore(Path(tempfile.mkdtemp(prefix="city-fusion-")))
    config = city_stage_config(Roi())
    task = CityTask(store=store, dataset="nuscenes", location=locations.pop(), scene_ids=tuple(s for s, _, _ in refs),
                    config=config)
    ref = task.run(*[r for _, _, three in refs for r in three])
    summary = json.loads(ref.file("city_metrics.json").read_text())
    city = read_city(*city_paths(ref.path))
    gt = read_gt(Path(ref.path) / GT_FILE)
    areas = [s.area for s in city.scenes]
    figures = {"scenes": len(refs), "by_drives": {b: summary["metrics"]["by_drives"][b]["GmAP"] for b in ("1", "2-3", "4+")},
               "all": summary["metrics"]["all"]["GmAP"], "per_scene": []}
    samples = [_samples([e.geometry], e.class_id == 0)[0] for e in gt.elements]
    gt_counts = {e.gt_id: int(np.sort(drive_counts(areas, s))[len(s) // 2]) for e, s in zip(gt.elements, samples)}
    for k, scene in enumerate(city.scenes):
        single_store = ArtifactStore(Path(tempfile.mkdtemp(prefix="city-single-")))
        single_task = CityTask(store=single_store, dataset="nuscenes", location=city.location,
                               scene_ids=(scene.scene_id,), config=config)
        three = [three for s, _, three in refs if s == scene.scene_id][0]
        single = read_city(*city_paths(single_task.run(*three).path))
        shapely.prepare(scene.area)

        def inside(geometry) -> bool:  # noqa: ANN001
            points = _samples([geometry], geometry.geom_type == "Polygon")[0]
            return bool(np.mean(shapely.intersects_xy(scene.area, points[:, 0], points[:, 1])) >= 0.5)

        shared_gt = [e for e in gt.elements if gt_counts[e.gt_id] >= 2 and inside(e.geometry)]
        if not shared_gt:
            continue
        sub_gt = CityGT(gt.dataset, gt.location, tuple(shared_gt), gt.next_id)

        def score(m: CityMap) -> float | None:
            kept = tuple(e for e in m.elements if inside(e.geometry()))
            return city_metrics(CityMap(m.dataset, m.location, m.frame, kept, (scene,), m.next_id), sub_gt,
                                MetricsConfig())["all"]["GmAP"]

        figures["per_scene"].append({"scene": scene.scene_id, "n_shared_gt": len(shared_gt),
                                     "single": score(single), "fused": score(city)})
    rows = [r for r in figures["per_scene"] if r["single"] is not None]
    figures["best_single"] = max((r["single"] for r in rows), default=None)
    figures["fused_beats_single_in"] = sum(r["fused"] > r["single"] for r in rows if r["fused"] is not None)
    figures["n_compared"] = len(rows)
    text = json.dumps(figures, indent=1)
    sys.stdout.write(text + "\n")
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
