"""What more training data adds: one demo network trained on a demo train split of a given size, at a
given (short) schedule, validated on the demo val scenes (the same bytes whatever the train size).

    nice -n 5 .venv/bin/python benchmarks/train_data.py --dataset av2 --label baseline \\
        [--config av2_train_extra=22 av2_train_worlds=5 ...] [--train-config av2_train_extra=10 ...] \\
        [--stage1-steps 400 --stage2-steps 800 --validations 4] [--out benchmarks/results/issue26-data.json]

`--config`: the DemoConfig generated (its fields, name=value); `--train-config`: train on the train
scenes of this smaller config only (the same bytes as that config generates: extra scenes and logs are
drawn, and take their slots, in order; the AV2 worlds are `--config`'s). Each run appends one record
to `--out` (`runs` of a JSON document): the DemoConfig fields given, the schedule, the
number of train scenes / frames, the seconds spent generating the demo data (0 when it was cached),
extracting the train split, computing the stage-2 BEV cache and training, and every validation point
(step, seconds, mAP / C-mAP / G-mAP) with the one keep-best kept. The train stage is the
content-addressed one of `make train-demo` (`pipelines.training`: `run_train`), one thread.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import re
import time
from pathlib import Path
from typing import Any

from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.stages.demo_data import demo_datasets, run_demo_data
from pipelines.stages.train import LEARNING_FILE, run_train
from pipelines.training import DEMO_SCHEDULES, demo_train_config, scene_pairs

ABOUT = ("benchmarks/train_data.py: one demo network per run, trained on a train split of the size given "
         "(train_config: a subset of the generated demo_config, the same bytes a smaller config makes), "
         "validated on the demo val scenes (the same bytes whatever the train size); seconds, frames, and "
         "every validation point (step, seconds, mAP / CmAP / GmAP)")
BEV_CACHE = re.compile(r"BEV features of (\d+) frames computed once in ([0-9.]+) s")


class _Messages(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def demo_config(pairs: list[str]) -> Any:
    """A DemoConfig from `field=value` pairs (values as JSON: 8, [4,3])."""
    from histrackmap.synthetic.demo import DemoConfig

    fields = {}
    for pair in pairs:
        name, _, text = pair.partition("=")
        value = _value(text)
        fields[name] = tuple(value) if isinstance(value, list) else value
    return DemoConfig(**fields), fields


def train_scenes(dataset: str, generated: Any, pairs: list[str], worlds: list[str]) -> tuple[tuple[str, ...], dict]:
    """The train scene ids of the smaller config `pairs` (every train scene when empty), of the AV2
    train worlds `worlds` only when given."""
    from histrackmap.synthetic.demo import av2_log_ids, av2_log_plans, nuscenes_scene_names

    if worlds:
        in_worlds = [p.log_id for p in av2_log_plans(0, generated) if p.split == "train" and p.world in worlds]
        return tuple(sorted(in_worlds)), {"av2_worlds": worlds}
    if not pairs:
        return (), {}
    config, fields = demo_config(pairs)
    sizes = ("nuscenes_train", "nuscenes_val", "av2_train", "av2_val")
    if any(getattr(config, n) != getattr(generated, n) for n in sizes):
        raise SystemExit(f"--train-config must keep --config's first-draw and val sizes ({', '.join(sizes)})")
    if dataset == "nuscenes":
        ids = nuscenes_scene_names(0, config.nuscenes_train, config.nuscenes_val, config.nuscenes_train_extra)["train"]
        every = nuscenes_scene_names(0, generated.nuscenes_train, generated.nuscenes_val, generated.nuscenes_train_extra)
    else:
        ids = av2_log_ids(0, config.av2_train, config.av2_val, config.av2_train_extra)["train"]
        every = av2_log_ids(0, generated.av2_train, generated.av2_val, generated.av2_train_extra)
    if not set(ids) <= set(every["train"]):
        raise SystemExit("--train-config asks for train scenes --config does not generate")
    return tuple(ids), fields


def run(args: argparse.Namespace) -> dict[str, Any]:
    store = ArtifactStore(args.cache)
    config, fields = demo_config(args.config)
    messages = _Messages()
    logging.getLogger().addHandler(messages)
    started = time.perf_counter()
    demo = run_demo_data(store, 0, config)
    generation_s = time.perf_counter() - started if demo.executed else 0.0
    train_set = next(d for d in demo_datasets(demo, "train") if d.dataset == args.dataset)
    val_set = next(d for d in demo_datasets(demo, "val") if d.dataset == args.dataset)
    subset, train_fields = train_scenes(args.dataset, config, args.train_config, args.av2_worlds)
    plan = RunPlan(datasets=(train_set,), scenes=subset)
    started = time.perf_counter()
    extracted = run_plan(plan, store, SyncExecutor(), progress=False)
    extract_s = time.perf_counter() - started
    pairs = scene_pairs(extracted)
    schedule = dataclasses.replace(DEMO_SCHEDULES[args.dataset], stage1_steps=args.stage1_steps,
                                   stage2_steps=args.stage2_steps, validations_per_stage=args.validations,
                                   stage3_steps=0)
    val_pairs = scene_pairs(run_plan(RunPlan(datasets=(val_set,)), store, SyncExecutor(), progress=False))
    started = time.perf_counter()
    ref = run_train(store, pairs, val_pairs, train_set, demo_train_config(args.dataset, schedule, threads=1))
    train_s = time.perf_counter() - started
    document = json.loads(ref.file(LEARNING_FILE).read_text())
    bev = [BEV_CACHE.search(line) for line in messages.lines]
    bev = [m for m in bev if m]
    frames = sum(len(_frames_of(e)) for e, _ in pairs)
    stages = [{"stage": s["stage"], "steps": len(s["steps"]), "seconds": round(s["seconds"], 1),
               "kept_step": s.get("kept_step"),
               "validation": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in p.items()
                               if k in ("step", "seconds", "mAP", "CmAP", "GmAP")} for p in s["validation"]]}
              for s in document["stages"]]
    return {"label": args.label, "dataset": args.dataset, "demo_config": fields, "train_config": train_fields,
            "train_scenes": len(pairs),
            "train_frames": frames, "trained_here": ref.executed,
            "schedule": {"stage1_steps": args.stage1_steps, "stage2_steps": args.stage2_steps,
                         "validations": args.validations, "stage2": "c1f3, track_gate 0.05, keep_best"},
            "seconds": {"demo_data_generation": round(generation_s, 1), "train_extract": round(extract_s, 1),
                        "bev_cache": float(bev[-1].group(2)) if bev else None, "train_stage": round(train_s, 1)},
            "bev_cache_frames": int(bev[-1].group(1)) if bev else None, "stages": stages,
            "load_avg_end": os.getloadavg(), "train_key": ref.key}


def _frames_of(extract_ref: Any) -> list[int]:
    import pyarrow.parquet as pq

    from pipelines.stages.extract import FRAMES_FILE

    return list(range(pq.ParquetFile(extract_ref.file(FRAMES_FILE)).metadata.num_rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=Path(".cache/histrackmap"))
    parser.add_argument("--dataset", choices=("nuscenes", "av2"), required=True)
    parser.add_argument("--label", required=True)
    parser.add_argument("--config", nargs="*", default=[], help="DemoConfig fields, name=value")
    parser.add_argument("--train-config", nargs="*", default=[], help="train on this smaller config's train scenes")
    parser.add_argument("--av2-worlds", nargs="*", default=[], help="train on the AV2 logs of these worlds only")
    parser.add_argument("--stage1-steps", type=int, default=400)
    parser.add_argument("--stage2-steps", type=int, default=800)
    parser.add_argument("--validations", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/issue26-data.json"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    record = run(args)
    print(json.dumps(record, indent=1), flush=True)
    document = json.loads(args.out.read_text()) if args.out.is_file() else {"about": ABOUT, "runs": []}
    document["runs"].append(record)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=1) + "\n")
    print(f"appended to {args.out}")


if __name__ == "__main__":
    main()
