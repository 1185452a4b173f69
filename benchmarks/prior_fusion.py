"""Does history-map prior fusion help? The paper's ablation (Table 4 style) on the demo, with seeds.

    .venv/bin/python benchmarks/prior_fusion.py [--encoder NETWORK.safetensors] [--dataset nuscenes]
                                                [--seeds 0 1 2] [--stage2-steps N] [--jobs 1]

From one shared stage-1 BEV encoder (default: the shipped demo network of the rig, whose encoder is its
stage-1 encoder, frozen in stage 2), each run trains the tiny network's decoder and prior fusion as the
demo recipe's stage 2 does (`pipelines.training.DEMO_SCHEDULES`: its clips and frames per step, learning
rate, track gate, pose noise, steps and validation points; the frozen BEV computed once per frame), with
the Map-Trajectory Prior Fusion on (the paper's model) or off (its baseline: no class embedding, no PV or
BEV prior), for each seed (decoder initialisation and clip sampling). Every validation scores the demo
val scenes (the network's own track ids); a run's figure is its kept point as the recipe keeps it (its
best validation, the mean of its `keep_best_metrics`; the last point is recorded too). Prints mean and spread (min-max) of mAP, C-mAP and
G-mAP per arm and writes `<out>/prior_fusion.json`. The runs go `--jobs` at a time, one thread each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

METRICS = ("mAP", "CmAP", "GmAP")


def one_run(arguments: list[str]) -> dict[str, Any]:
    from benchmarks import ceilings

    parser_args = ceilings.build_parser().parse_args(arguments)
    return ceilings.run(parser_args)


def kept_point(curve: list[dict[str, Any]], metrics: tuple[str, ...] = ("mAP",)) -> dict[str, Any]:
    """The validation point the demo recipe ends a stage with (`keep_best`: its best
    `training.validation_score` on `metrics`; ties: the earlier)."""
    from histrackmap.training.training import validation_score

    best = curve[0]
    for point in curve[1:]:
        if validation_score(point, metrics) > validation_score(best, metrics):
            best = point
    return best


def arm_table(records: list[dict[str, Any]], fusion: bool, which: str, metrics: tuple[str, ...]) -> dict[str, Any]:
    points = [kept_point(r["curve"], metrics) if which == "kept" else r["curve"][-1] for r in records
              if r["prior_fusion"] is fusion]
    arm: dict[str, Any] = {}
    for metric in METRICS:
        values = [point[metric] for point in points]
        arm[metric] = {"mean": round(statistics.mean(values), 4), "min": min(values), "max": max(values),
                       "values": values}
    arm["steps"] = [point["step"] for point in points]
    return arm


def main(argv: list[str] | None = None) -> int:
    from pipelines.training import DEMO_SCHEDULES

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--encoder", type=Path, default=None, help="shared stage-1 encoder (default: the shipped network's)")
    parser.add_argument("--dataset", choices=("nuscenes", "av2"), default="nuscenes")
    parser.add_argument("--variant", default="demo")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--stage2-steps", type=int, default=0, help="0: the demo schedule's")
    parser.add_argument("--validations", type=int, default=0, help="validation points (0: the demo schedule's)")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--cache", type=Path, default=Path(".cache/histrackmap"))
    parser.add_argument("--out", type=Path, default=Path("out/benchmarks/prior_fusion"))
    args = parser.parse_args(argv)
    schedule = DEMO_SCHEDULES[args.dataset]
    steps = args.stage2_steps or schedule.stage2_steps
    val_every = max(1, steps // (args.validations or schedule.validations_per_stage))
    runs = []
    for seed in args.seeds:
        for fusion in (True, False):
            runs.append(["--dataset", args.dataset, "--source", "frozen",
                         *(["--encoder", str(args.encoder)] if args.encoder else []),
                         "--variant", args.variant, "--steps", str(steps), "--val-every", str(val_every),
                         "--clips", str(schedule.stage2_clips_per_step), "--clip-frames", str(schedule.stage2_clip_frames),
                         "--lr", str(schedule.stage2_lr), "--min-lr-ratio", str(schedule.stage2_min_lr_ratio),
                         "--track-gate", str(schedule.stage2_track_gate),
                         "--warmup", str(schedule.warmup_steps), "--stage3-steps", str(schedule.stage3_steps),
                         "--stage3-lr", str(schedule.lr), "--pose-noise-t", str(schedule.pose_noise_t_m),
                         "--pose-noise-r", str(schedule.pose_noise_r_rad),
                         "--seed", str(seed), "--threads", "1", "--cache", str(args.cache),
                         "--out", str(args.out), "--label", f"fusion-{'on' if fusion else 'off'}",
                         *([] if fusion else ["--no-prior-fusion"])])
    with ProcessPoolExecutor(args.jobs) as pool:
        records = list(pool.map(one_run, runs))
    table: dict[str, Any] = {}
    for which in ("kept", "last"):
        for fusion in (True, False):
            arm = arm_table(records, fusion, which, schedule.keep_best_metrics)
            table[f"{'on' if fusion else 'off'}_{which}"] = arm
            print(f"prior fusion {'on ' if fusion else 'off'} ({which}): " + "  ".join(
                f"{m} {arm[m]['mean']:.3f} [{arm[m]['min']:.3f}, {arm[m]['max']:.3f}]" for m in METRICS))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "prior_fusion.json").write_text(json.dumps(
        {"encoder": str(args.encoder or f"shipped demo-{args.dataset}"), "dataset": args.dataset, "seeds": args.seeds,
         "stage2_steps": steps, "val_every": val_every, "schedule": dataclasses.asdict(schedule), "arms": table,
         "runs": [{"seed": r["seed"], "prior_fusion": r["prior_fusion"], "curve": r["curve"]} for r in records]},
        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
