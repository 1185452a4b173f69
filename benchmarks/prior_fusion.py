"""Does history-map prior fusion help? The paper's ablation (Table 4 style) on the demo, with seeds.

    .venv/bin/python benchmarks/prior_fusion.py --encoder STAGE1.safetensors [--seeds 0 1 2]
                                                [--stage2-steps 200] [--stage3-steps 100] [--jobs 2]

From one shared stage-1 BEV encoder (`benchmarks/bev_pretrain.py --save`), each run trains the tiny
network's decoder and prior fusion as the demo recipe does, shortened: stage 2 on the frozen BEV
computed once per frame (6 clips per step), then stage 3 (joint, 1 clip per step), with the
Map-Trajectory Prior Fusion on (the paper's model) or off (its baseline: no class embedding, no PV
or BEV prior), for each seed (decoder initialisation and clip sampling). Scores the demo val scenes
(the network's own track ids) at the end; prints mean and spread (min-max) of mAP, C-mAP and G-mAP
per arm and writes `<out>/prior_fusion.json`. The runs go `--jobs` at a time, one thread each.
"""

from __future__ import annotations

import argparse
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--encoder", type=Path, required=True, help="shared stage-1 checkpoint")
    parser.add_argument("--dataset", choices=("nuscenes", "av2"), default="nuscenes")
    parser.add_argument("--variant", default="demo")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--stage2-steps", type=int, default=200)
    parser.add_argument("--stage3-steps", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=Path(".cache/histrackmap"))
    parser.add_argument("--out", type=Path, default=Path("out/benchmarks/prior_fusion"))
    args = parser.parse_args(argv)
    runs = []
    for seed in args.seeds:
        for fusion in (True, False):
            runs.append(["--dataset", args.dataset, "--source", "frozen", "--encoder", str(args.encoder),
                         "--variant", args.variant, "--steps", str(args.stage2_steps),
                         "--stage3-steps", str(args.stage3_steps), "--val-every", str(args.stage2_steps),
                         "--seed", str(seed), "--threads", "1", "--cache", str(args.cache),
                         "--pose-noise-t", "0.1", "--pose-noise-r", "0.02",  # the demo schedule's
                         "--out", str(args.out), "--label", f"fusion-{'on' if fusion else 'off'}",
                         *([] if fusion else ["--no-prior-fusion"])])
    with ProcessPoolExecutor(args.jobs) as pool:
        records = list(pool.map(one_run, runs))
    table: dict[str, Any] = {}
    for fusion in (True, False):
        finals = [r["curve"][-1] for r in records if r["prior_fusion"] is fusion]
        arm = {}
        for metric in METRICS:
            values = [point[metric] for point in finals]
            arm[metric] = {"mean": round(statistics.mean(values), 4), "min": min(values), "max": max(values),
                           "values": values}
        table["on" if fusion else "off"] = arm
        print(f"prior fusion {'on ' if fusion else 'off'}: " + "  ".join(
            f"{m} {arm[m]['mean']:.3f} [{arm[m]['min']:.3f}, {arm[m]['max']:.3f}]" for m in METRICS))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "prior_fusion.json").write_text(json.dumps(
        {"encoder": str(args.encoder), "dataset": args.dataset, "seeds": args.seeds,
         "stage2_steps": args.stage2_steps, "stage3_steps": args.stage3_steps, "arms": table}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
