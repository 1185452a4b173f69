"""The oracle: the GT replayed as predictions (simulate, noise 0, GT track ids) through predict ->
merge -> city on the demo val scenes of both datasets. G-mAP (paper protocol) and GlobalMapNet's
GAP (`GMN_*`, on its own GT map) per scene and per city, beside GAP's protocol ceiling: the paper
protocol's GT itself (each scene's GT tracks; the city GT), taken as a map with score 1 and scored
by GAP on GlobalMapNet's GT. Where the oracle reaches the ceiling, the merge and the fold lose
nothing; what is left is the two protocols' GT not being the same lines (see README, "City maps").

    .venv/bin/python benchmarks/city_oracle.py [--merge resolution|maptracker] [--cache DIR] [--json FILE]

`--merge maptracker`: MapTracker's merge exactly (`MergeConfig()`: convex-hull crossings, 0.5 m
simplification) instead of the build's default (`MergeConfig.resolution_preserving()`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _ceiling(frames, tracks, gmn, roi) -> list:  # noqa: ANN001
    """GAP records of the paper-protocol GT (tracks as a map of score 1) on the GMN GT."""
    import numpy as np
    import shapely

    from data_specs.common import poses_to_numpy
    from histrackmap.city.region import driven_area
    from histrackmap.metrics.gap import clip_gt, gap_records, gap_thresholds
    from histrackmap.types import MapClass

    area = driven_area(poses_to_numpy(frames.column("ego2global")), roi)
    out = []
    for c in MapClass:
        lines = [shapely.get_coordinates(p.exterior if c == MapClass.PED_CROSSING else p)
                 for cls, geometry in tracks if cls == c for p in shapely.get_parts(geometry)]
        out.append(gap_records(lines, np.ones(len(lines)), clip_gt(gmn.of_class(int(c)), area), gap_thresholds(roi)))
    return out


def main() -> None:
    import pyarrow.parquet as pq

    from histrackmap.city.gt import element_lines
    from histrackmap.city.scene_gt import city_gmn_map, gmn_from_table, read_city_gmn
    from histrackmap.city.table import GT_FILE, city_paths, read_city, read_gt
    from histrackmap.merge.config import MergeConfig
    from histrackmap.metrics.gap import clip_gt, gap_records, gap_thresholds, summarise
    from histrackmap.predictors.simulate import noise_level
    from histrackmap.tracking import TrackerConfig
    from histrackmap.types import MapClass, Roi
    from pipelines.cache import ArtifactStore
    from pipelines.dag import RunPlan, run_plan
    from pipelines.executor import open_executor
    from pipelines.stages import extract
    from pipelines.stages.city import city_stage_config, read_city_metrics
    from pipelines.stages.demo_data import demo_datasets, run_demo_data
    from pipelines.stages.evaluate import EvaluateConfig
    from pipelines.stages.gap import read_gmn, read_scene_gt
    from pipelines.stages.merge import MergeStageConfig
    from pipelines.stages.predict import PredictConfig
    from pipelines.stages.report import ReportConfig

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=REPO / ".cache" / "histrackmap")
    parser.add_argument("--merge", choices=("resolution", "maptracker"), default="resolution")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    store = ArtifactStore(args.cache)
    demo = run_demo_data(store, 0)
    datasets = tuple(demo_datasets(demo, "val"))
    predict = PredictConfig("simulate", simulate=noise_level(0, emit_track_ids=True), tracker=TrackerConfig())
    merge = MergeStageConfig(MergeConfig()) if args.merge == "maptracker" else MergeStageConfig()
    plan = RunPlan(datasets=datasets, predict=predict, merge=merge, evaluate=EvaluateConfig(),
                   report=ReportConfig(predictor="simulate", splits=tuple((d.dataset, d.split) for d in datasets)),
                   city=city_stage_config(Roi()))
    with open_executor("local", workers=2) as executor:
        result = run_plan(plan, store, executor, progress=False)
    if not result.ok:
        raise SystemExit(f"the oracle run failed: {[f.describe() for f in result.failures]}")
    rows = {r["scene_id"]: r for r in pq.read_table(result.report.file("scene_report.parquet")).to_pylist()}
    keys = ("GmAP", "GmAP_ped", "GmAP_div", "GmAP_bou", "GMN_mGAP", "GMN_GAP_ped", "GMN_GAP_div", "GMN_GAP_bou")
    figures: dict = {"merge": args.merge, "scenes": [], "cities": []}
    for s in result.scenes:
        frames = extract.read_frames(s.refs["extract"])
        tracks = [(c, g) for c, _, g in read_scene_gt(s.refs["gap"])]
        _, gmn = gmn_from_table(read_gmn(s.refs["gap"])[0])
        ceiling = summarise(_ceiling(frames, tracks, gmn, Roi()))
        figures["scenes"].append({"dataset": s.scene.dataset, "scene": s.scene.scene_id,
                                  **{k: rows[s.scene.scene_id].get(k) for k in keys},
                                  "GMN_mGAP_ceiling": ceiling["mGAP"]})
    for (dataset, location), ref in sorted(result.cities.items()):
        metrics = read_city_metrics(ref)["metrics"]["all"]
        fold = Path(ref.path)
        gt = read_gt(fold / GT_FILE)
        ceiling = None
        if (fold / "gmn_gt.parquet").exists():
            import numpy as np
            import shapely

            gmn = city_gmn_map(*read_city_gmn(fold))
            city = read_city(*city_paths(fold))
            area = shapely.union_all(np.array([scene.area for scene in city.scenes], dtype=object))
            parts = []
            for c in MapClass:
                lines = [line for e in gt.elements if e.class_id == c for line in element_lines(e)]
                parts.append(gap_records(lines, np.ones(len(lines)), clip_gt(gmn.of_class(int(c)), area),
                                         gap_thresholds(Roi())))
            ceiling = summarise(parts)["mGAP"]
        figures["cities"].append({"dataset": dataset, "location": location, **{k: metrics.get(k) for k in keys},
                                  "GMN_mGAP_ceiling": ceiling, "n_gt": len(gt.elements)})
    lines = ["| dataset | scene / city | G-mAP (ped / div / bou) | GMN mGAP (ped / div / bou) | GMN ceiling |",
             "|---|---|---|---|---|"]

    def f(value) -> str:  # noqa: ANN001
        return "-" if value is None or value != value else f"{value:.3f}"

    for row in figures["scenes"] + figures["cities"]:
        name = row.get("scene") or f"city {row['location']}"
        lines.append(f"| {row['dataset']} | {name} | {f(row['GmAP'])} ({f(row['GmAP_ped'])} / {f(row['GmAP_div'])} / "
                     f"{f(row['GmAP_bou'])}) | {f(row['GMN_mGAP'])} ({f(row['GMN_GAP_ped'])} / {f(row['GMN_GAP_div'])} / "
                     f"{f(row['GMN_GAP_bou'])}) | {f(row['GMN_mGAP_ceiling'])} |")
    sys.stdout.write("\n".join(lines) + "\n")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=1) + "\n")


if __name__ == "__main__":
    main()
