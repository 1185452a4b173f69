"""Why does the decoder plateau? One trained network, several ways of scoring it (issue 25 item 2).

    .venv/bin/python benchmarks/decoder_diagnosis.py --checkpoint CEILINGS_SAVE [--source oracle|frozen]
                                                     [--train-scenes 4] [--out FILE]

For a network saved by `benchmarks/ceilings.py --save` (its BEV: the oracle raster, or the frozen
shipped encoder), on the demo nuScenes val scenes and on the first `--train-scenes` train scenes:

- `tracked` / `untracked` (the track state emptied before every frame) mAP, with the AP of every
  class at every chamfer threshold (0.5 / 1.0 / 1.5 m): which thresholds and classes bind;
- `rank_oracle`: the same predictions re-scored by their distance to the nearest GT element of their
  class (`1 / (1 + d)`, 0 beyond 1.5 m): the mAP a perfect score would give the decoded geometry (the
  geometry's ceiling; the gap to it is the score's ranking);
- `recall_at`: the fraction of GT elements that some prediction (any score) lies within 0.5 / 1.0 /
  1.5 m of: what the queries cover at all.

Train vs val tells over-fitting from under-fitting. Prints one JSON line per (split, way).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from histrackmap.geometry.polyline import resample_polylines  # noqa: E402
from histrackmap.metrics.chamfer import nearest_gt  # noqa: E402
from histrackmap.metrics.inputs import scene_inputs  # noqa: E402

THRESHOLDS_M = (0.5, 1.0, 1.5)


def gt_distances(frames: pa.Table, gt: pa.Table, predictions: pa.Table, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Per prediction row: the chamfer distance to the nearest GT of its class and frame (inf beyond
    1.5 m), and per GT row the distance of its nearest prediction (inf beyond 1.5 m)."""
    scene = scene_inputs(frames, gt, predictions)
    pred, truth = scene.predictions, scene.gt
    if len(pred.score) == 0 or len(truth) == 0:
        return np.full(len(pred.score), np.inf), np.full(len(truth), np.inf)
    pred_points = resample_polylines(list(pred.points), num_points)
    gt_points = resample_polylines(list(truth.points), num_points)
    groups = int(max(pred.class_id.max(), truth.class_id.max())) + 1
    pred_group = pred.frame_index * groups + pred.class_id
    gt_group = truth.frame_index * groups + truth.class_id
    distance, _ = nearest_gt(pred_points, pred_group, gt_points, gt_group, max(THRESHOLDS_M))
    reverse, _ = nearest_gt(gt_points, gt_group, pred_points, pred_group, max(THRESHOLDS_M))
    return distance, reverse


def evaluate_way(model: torch.nn.Module, config: Any, scenes: Any, images: Any, features: Any) -> dict[str, Any]:
    from histrackmap.metrics import MetricsConfig, evaluate_scene, pool
    from histrackmap.model.predictor import run_scene

    metrics_config = MetricsConfig(roi=config.roi, metrics=("map",), cmap_derive_track_ids="never")
    results, oracle_results, reverse_all = [], [], []
    for frame_table, gt in scenes.scenes:
        predictions = run_scene(model, frame_table, scenes.dataroot, images=images, features=features)
        results.append(evaluate_scene(frame_table, gt, predictions, None, metrics_config))
        distance, reverse = gt_distances(frame_table, gt, predictions, config.num_points)
        rescored = np.where(np.isfinite(distance), 1.0 / (1.0 + distance), 0.0).astype(np.float32)
        column = predictions.schema.get_field_index("score")
        oracle = predictions.set_column(column, "score", pa.array(rescored, type=predictions.schema.field("score").type))
        oracle_results.append(evaluate_scene(frame_table, gt, oracle, None, metrics_config))
        reverse_all.append(reverse)
    summary, oracle_summary = pool(results), pool(oracle_results)
    reverse = np.concatenate(reverse_all)
    table = summary.metrics["map"].summary()
    return {"mAP": round(summary.mean("map"), 4), "rank_oracle_mAP": round(oracle_summary.mean("map"), 4),
            "AP_at": {label: {t: round(v, 3) for t, v in c["AP_at"].items()} for label, c in table["classes"].items()},
            "rank_oracle_AP_at": {label: {t: round(v, 3) for t, v in c["AP_at"].items()}
                                  for label, c in oracle_summary.metrics["map"].summary()["classes"].items()},
            "recall_at": {f"{t:g}": round(float((reverse <= t).mean()), 3) for t in THRESHOLDS_M},
            "n_gt": int(len(reverse))}


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    from ceilings import SHIPPED, by_frame, demo_scenes
    from track_duplicates import Untracked

    from histrackmap.model.checkpoint import load_checkpoint
    from histrackmap.training.data import SceneFrameCache, TrainingScene
    from histrackmap.training.features import encode_frames, oracle_frames
    from histrackmap.training.validation import ValidationScenes

    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(args.checkpoint)
    train_paths, val_paths, root = demo_scenes(args.cache, args.dataset)
    splits = {"val": val_paths, "train": train_paths[:args.train_scenes]}
    encoder = None
    if args.source == "frozen":
        encoder, _ = load_checkpoint(SHIPPED / f"demo-{args.dataset}.safetensors")
    out = []
    for split, paths in splits.items():
        if not paths:
            continue
        scenes = ValidationScenes.from_files(paths, root)
        cache = SceneFrameCache([s for s in (TrainingScene.from_files(f, g) for f, g in paths) if s.frames], root,
                                model.config)
        features = by_frame(cache, oracle_frames(model, cache) if encoder is None else encode_frames(encoder, cache))
        images = lambda frame, scenes=scenes: scenes.images(model, frame)  # noqa: E731
        for way, network in (("tracked", model), ("untracked", Untracked(model))):
            record = {"split": split, "way": way, "checkpoint": str(args.checkpoint), "source": args.source,
                      **evaluate_way(network, model.config, scenes, images, features)}
            print(json.dumps(record), flush=True)
            out.append(record)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--dataset", choices=("nuscenes", "av2"), default="nuscenes")
    parser.add_argument("--source", choices=("oracle", "frozen"), default="oracle")
    parser.add_argument("--train-scenes", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache", type=Path, default=Path(".cache/histrackmap"))
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    records = run(args)
    if args.out:
        from histrackmap.fileio import atomic_write_json

        atomic_write_json(args.out, records, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
