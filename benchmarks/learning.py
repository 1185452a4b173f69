"""Does the network learn? The demo networks on the demo val scenes they never trained on.

    .venv/bin/python benchmarks/learning.py [--cache DIR] [--datasets nuscenes av2] [--out DIR]
                                            [--no-ablation] [--stage1-steps N --stage3-steps N]

For each dataset: trains (or takes from the cache: the same content-addressed `train` stage as
`make train-demo`) the tiny network with the demo schedule, and prints its pooled mAP, C-mAP and
G-mAP on the val scenes with the network's own track ids (goal, issue 8: mAP >= 0.50, C-mAP >= 0.35,
G-mAP >= 0.30). Then the paper's ablation (Table 4 style): the same budget with the Map-Trajectory
Prior Fusion off; and its pose-noise study: the trained model with Gaussian noise on the motion
that warps the history maps (0, 0.1 m / 0.01 rad, 0.2 m / 0.02 rad). Writes `<out>/learning.json`
(every validation point: step, wall seconds, mAP, C-mAP, G-mAP, per class) and
`<out>/learning.png` (the curves against steps and wall time).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.dag import RunPlan
from pipelines.executor import SyncExecutor
from pipelines.stages.demo_data import demo_datasets, run_demo_data
from pipelines.stages.train import LEARNING_FILE, WEIGHTS_FILE
from pipelines.training import DEMO_SCHEDULES, DemoSchedule, demo_train_config, scene_pairs, train_datasets

GOAL = {"mAP": 0.50, "CmAP": 0.35, "GmAP": 0.30}
POSE_NOISE = ((0.0, 0.0), (0.1, 0.01), (0.2, 0.02))  # (metres, radians), the paper's levels


def trained(store: ArtifactStore, dataset: str, schedule: DemoSchedule, progress: bool) -> ArtifactRef:
    demo = run_demo_data(store, 0)
    train_set = next(d for d in demo_datasets(demo, "train") if d.dataset == dataset)
    held_out = {d.dataset: d for d in demo_datasets(demo, "val")}
    plan = RunPlan(datasets=(train_set,))
    refs = train_datasets(store, SyncExecutor(), [train_set], held_out,
                          {dataset: demo_train_config(dataset, schedule)}, plan=plan, progress=progress)
    return refs[dataset]


def pose_noise_table(store: ArtifactStore, ref: ArtifactRef, dataset: str) -> list[dict[str, Any]]:
    from pipelines.dag import run_plan

    from histrackmap.model.checkpoint import load_checkpoint
    from histrackmap.training.validation import ValidationScenes, validate
    from pipelines.stages.extract import FRAMES_FILE
    from pipelines.stages.gt_tracks import GT_FILE

    demo = run_demo_data(store, 0)
    val = next(d for d in demo_datasets(demo, "val") if d.dataset == dataset)
    pairs = scene_pairs(run_plan(RunPlan(datasets=(val,)), store, SyncExecutor(), progress=False))
    scenes = ValidationScenes.from_files([(e.file(FRAMES_FILE), g.file(GT_FILE)) for e, g in pairs], val.root_path)
    model, _ = load_checkpoint(ref.file(WEIGHTS_FILE))
    rows = []
    for t_m, r_rad in POSE_NOISE:
        result = validate(model, scenes, metrics=("map", "cmap", "gmap"), pose_noise_t_m=t_m, pose_noise_r_rad=r_rad)
        rows.append({"noise_t_m": t_m, "noise_r_rad": r_rad, **{k: result[k] for k in ("mAP", "CmAP", "GmAP")}})
    return rows


def curve(ref: ArtifactRef) -> list[dict[str, Any]]:
    """Every validation point of the run, with the step counted over all stages."""
    document = json.loads(ref.file(LEARNING_FILE).read_text())
    points, offset_steps, offset_s = [], 0, 0.0
    for stage in document["stages"]:
        for point in stage["validation"]:
            points.append({**point, "stage": stage["stage"], "total_step": offset_steps + point["step"],
                           "total_seconds": offset_s + point["seconds"]})
        offset_steps += len(stage["steps"])
        offset_s += stage["seconds"]
    return points


def plot(curves: dict[tuple[str, bool], list[dict[str, Any]]], target: Path) -> None:
    """One row per dataset; colour = metric, solid = the full model, dashed = prior fusion off."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = list(dict.fromkeys(dataset for dataset, _ in curves))
    figure, axes = plt.subplots(len(datasets), 2, figsize=(11, 3.6 * len(datasets)), squeeze=False)
    colours = {"mAP": "tab:blue", "CmAP": "tab:orange", "GmAP": "tab:green"}
    for row, dataset in zip(axes, datasets):
        for (name, prior_fusion), points in curves.items():
            if name != dataset:
                continue
            style = "-" if prior_fusion else "--"
            variant = "HisTrackMap" if prior_fusion else "prior fusion off"
            for metric, colour in colours.items():
                ys = [p.get(metric) or 0.0 for p in points]
                row[0].plot([p["total_step"] for p in points], ys, style, color=colour, marker="o", ms=3,
                            label=f"{metric}, {variant}")
                row[1].plot([p["total_seconds"] / 60.0 for p in points], ys, style, color=colour, marker="o", ms=3)
        for axis, label in zip(row, ("training steps (all stages; validation in stage 3)", "training wall time (min)")):
            axis.set_title(f"{dataset}: pooled AP on the demo val scenes", fontsize=9)
            axis.set_xlabel(label)
            axis.set_ylim(0, 0.55)
            axis.grid(alpha=0.3)
            for metric, value in GOAL.items():
                axis.axhline(value, color=colours[metric], lw=0.8, ls=":")
        row[0].legend(fontsize=7, loc="upper left", ncol=2)
    figure.text(0.5, 0.005, "dotted lines: issue 8's goals (mAP 0.50, C-mAP 0.35, G-mAP 0.30)", ha="center",
                fontsize=8)
    figure.tight_layout(rect=(0, 0.02, 1, 1))
    figure.savefig(target, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=Path(".cache/histrackmap"))
    parser.add_argument("--datasets", nargs="+", default=["nuscenes", "av2"], choices=("nuscenes", "av2"))
    parser.add_argument("--out", type=Path, default=Path("out/benchmarks"))
    parser.add_argument("--no-ablation", action="store_true", help="skip the prior-fusion-off run")
    parser.add_argument("--stage1-steps", type=int, default=None)
    parser.add_argument("--stage3-steps", type=int, default=None)
    parser.add_argument("--progress", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    store = ArtifactStore(args.cache)
    overrides = {k: v for k, v in (("stage1_steps", args.stage1_steps), ("stage3_steps", args.stage3_steps))
                 if v is not None}
    report: dict[str, Any] = {"goal": GOAL, "datasets": {}}
    curves: dict[tuple[str, bool], list[dict[str, Any]]] = {}  # (dataset, prior fusion on) -> curve
    for dataset in args.datasets:
        schedule = dataclasses.replace(DEMO_SCHEDULES[dataset], **overrides)
        ref = trained(store, dataset, schedule, args.progress)
        points = curve(ref)
        curves[(dataset, True)] = points
        final = points[-1] if points else {}
        entry: dict[str, Any] = {"checkpoint": str(ref.file(WEIGHTS_FILE)), "train_key": ref.key,
                                 "schedule": dataclasses.asdict(schedule),
                                 "final": {k: final.get(k) for k in ("mAP", "CmAP", "GmAP")}, "curve": points}
        print(f"{dataset}: pooled val mAP {final.get('mAP', 0):.3f}, C-mAP {final.get('CmAP', 0):.3f}, "
              f"G-mAP {final.get('GmAP', 0):.3f} after {final.get('total_step')} steps, "
              f"{final.get('total_seconds', 0) / 60:.1f} min (goal {GOAL})", flush=True)
        if not args.no_ablation:
            ablated = trained(store, dataset, dataclasses.replace(schedule, prior_fusion=False), args.progress)
            ablation_points = curve(ablated)
            curves[(dataset, False)] = ablation_points
            last = ablation_points[-1] if ablation_points else {}
            entry["no_prior_fusion"] = {k: last.get(k) for k in ("mAP", "CmAP", "GmAP")}
            print(f"{dataset} without prior fusion: mAP {last.get('mAP', 0):.3f}, C-mAP {last.get('CmAP', 0):.3f}, "
                  f"G-mAP {last.get('GmAP', 0):.3f}", flush=True)
        entry["pose_noise"] = pose_noise_table(store, ref, dataset)
        for row in entry["pose_noise"]:
            print(f"{dataset} pose noise {row['noise_t_m']} m / {row['noise_r_rad']} rad: mAP {row['mAP']:.3f}, "
                  f"C-mAP {row['CmAP']:.3f}, G-mAP {row['GmAP']:.3f}", flush=True)
        report["datasets"][dataset] = entry
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "learning.json").write_text(json.dumps(report, indent=1))
    plot(curves, args.out / "learning.png")
    print(f"wrote {args.out / 'learning.json'} and {args.out / 'learning.png'}")


if __name__ == "__main__":
    main()
