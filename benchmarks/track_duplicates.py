"""Do tracks cost accuracy? Tracked vs untracked mAP at the same weights, and duplicate pairs (issue 25).

    .venv/bin/python benchmarks/track_duplicates.py --dataset nuscenes [--checkpoint PATH] [--source oracle|images]
                                                    [--out benchmarks/results/issue25-tracks.json] [--label NAME]

For one network (default: the shipped demo network of `--dataset`) over the demo val scenes, four
ways of running it: `tracked` (the predictor, track queries carried frame to frame) and `untracked`
(each frame decoded afresh: the track state emptied before every frame, the BEV memory kept), each
with the duplicate suppression off (`duplicate_m` 0) and on (the config's value,
`histrackmap.model.suppression`). Per way: pooled mAP / C-mAP / G-mAP (C-mAP and G-mAP mean
something for the tracked ways only), the predictions >= 0.4 per frame, and **duplicate pairs per
frame**: pairs of predictions of one frame, both scored >= 0.4, whose nearest GT element of their
class (chamfer, both resampled to the network's points) is the same one within 1.5 m — split into
pairs of two tracks, of a track and an untracked query, and of two untracked queries.

`--source oracle`: the network reads the oracle BEV (`features.oracle_features`) of each frame, as
`benchmarks/ceilings.py` trains it (pass its `--save` checkpoint); `images`: the cameras.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from histrackmap.geometry.polyline import resample_polylines  # noqa: E402
from histrackmap.metrics.chamfer import nearest_gt  # noqa: E402
from histrackmap.metrics.inputs import scene_inputs  # noqa: E402
from histrackmap.model.model import HisTrackMap, TrackState  # noqa: E402

DUPLICATE_SCORE = 0.4
DUPLICATE_GT_M = 1.5
SHIPPED = Path(__file__).resolve().parents[1] / "histrackmap" / "model" / "weights"


class Untracked(torch.nn.Module):
    """The network with its track state emptied before every frame (BEV memory and track ids kept)."""

    def __init__(self, model: HisTrackMap) -> None:
        super().__init__()
        self.inner = model
        self.config = model.config

    def forward(self, inputs, state: TrackState):  # noqa: ANN001, ANN201
        fresh = dataclasses.replace(TrackState.empty(self.config, device=state.points.device), bev=state.bev,
                                    next_id=state.next_id)
        return self.inner(inputs, fresh)


def duplicate_pairs(frames, gt, predictions, num_points: int) -> dict[str, int]:  # noqa: ANN001
    """Duplicate pairs of one scene (see the module doc), by kind."""
    scene = scene_inputs(frames, gt, predictions)
    pred, truth = scene.predictions, scene.gt
    keep = np.flatnonzero(pred.score >= DUPLICATE_SCORE)
    counts = {"pairs": 0, "track_pairs": 0, "mixed_pairs": 0, "untracked_pairs": 0, "above": int(len(keep)),
              "above_within_0.5m": 0, "above_within_1.0m": 0, "gt_found_1.0m": 0, "gt": int(len(truth))}
    if len(keep) == 0 or len(truth) == 0:
        return counts
    pred_points = resample_polylines([pred.points[i] for i in keep], num_points)
    gt_points = resample_polylines(truth.points, num_points)
    groups = int(max(pred.class_id.max(), truth.class_id.max())) + 1
    pred_group = pred.frame_index[keep] * groups + pred.class_id[keep]
    gt_group = truth.frame_index * groups + truth.class_id
    distance, nearest = nearest_gt(pred_points, pred_group, gt_points, gt_group, DUPLICATE_GT_M)
    counts["above_within_0.5m"] = int((distance <= 0.5).sum())
    counts["above_within_1.0m"] = int((distance <= 1.0).sum())
    counts["gt_found_1.0m"] = int(len(np.unique(nearest[distance <= 1.0])))
    counts["gt"] = int(len(truth))
    tracked = pred.track_known[keep]
    for g in np.unique(nearest[nearest >= 0]):
        members = tracked[nearest == g]
        n, t = len(members), int(members.sum())
        counts["pairs"] += n * (n - 1) // 2
        counts["track_pairs"] += t * (t - 1) // 2
        counts["mixed_pairs"] += t * (n - t)
        counts["untracked_pairs"] += (n - t) * (n - t - 1) // 2
    return counts


def evaluate(model: torch.nn.Module, config, val, images, features) -> dict[str, Any]:  # noqa: ANN001
    from histrackmap.merge import merge_scene
    from histrackmap.metrics import MetricsConfig, evaluate_scene, pool
    from histrackmap.model.predictor import run_scene

    started = time.perf_counter()
    metrics_config = MetricsConfig(roi=config.roi, metrics=("map", "cmap", "gmap"), cmap_derive_track_ids="never")
    results, totals, frames = [], {}, 0
    for frame_table, gt in val.scenes:
        predictions = run_scene(model, frame_table, val.dataroot, images=images, features=features)
        results.append(evaluate_scene(frame_table, gt, predictions, merge_scene(frame_table, predictions),
                                      metrics_config))
        for key, value in duplicate_pairs(frame_table, gt, predictions, config.num_points).items():
            totals[key] = totals.get(key, 0) + value
        frames += frame_table.num_rows
    summary = pool(results)
    out: dict[str, Any] = {name: round(summary.mean(metric), 4)
                           for name, metric in (("mAP", "map"), ("CmAP", "cmap"), ("GmAP", "gmap"))}
    out.update({f"AP_{k}": round(v, 4) for k, v in summary.metrics["map"].class_aps().items()})
    out["frames"] = frames
    out.update({f"{k}_per_frame": round(v / max(1, frames), 3) for k, v in totals.items()})
    out["seconds"] = round(time.perf_counter() - started, 1)
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    from ceilings import by_frame, demo_scenes
    from histrackmap.model.checkpoint import load_checkpoint
    from histrackmap.training.data import SceneFrameCache, TrainingScene
    from histrackmap.training.features import oracle_frames
    from histrackmap.training.validation import ValidationScenes

    torch.set_num_threads(args.threads)
    checkpoint = args.checkpoint or SHIPPED / f"demo-{args.dataset}.safetensors"
    model, _ = load_checkpoint(checkpoint)
    _, val_paths, root = demo_scenes(args.cache, args.dataset)
    val = ValidationScenes.from_files(val_paths, root)
    features = None
    if args.source == "oracle":
        scenes = [s for s in (TrainingScene.from_files(f, g) for f, g in val_paths) if s.frames]
        cache = SceneFrameCache(scenes, root, model.config)
        features = by_frame(cache, oracle_frames(model, cache))
    images = lambda frame: val.images(model, frame)  # noqa: E731
    if args.inherit_m is not None:
        model.config = dataclasses.replace(model.config, inherit_m=args.inherit_m)
    base = model.config
    threshold = args.duplicate_m if args.duplicate_m is not None else (base.duplicate_m or 1.0)
    record: dict[str, Any] = {"dataset": args.dataset, "checkpoint": str(checkpoint), "source": args.source,
                              "label": args.label or checkpoint.stem, "duplicate_m": threshold,
                              "inherit_m": base.inherit_m, "ways": {}}
    for name, tracked, duplicate_m in (("tracked", True, 0.0), ("tracked+suppression", True, threshold),
                                       ("untracked", False, 0.0), ("untracked+suppression", False, threshold)):
        _set(model, duplicate_m)
        network = model if tracked else Untracked(model)
        record["ways"][name] = evaluate(network, model.config, val, images, features)
        print(name, json.dumps(record["ways"][name]), flush=True)
    _set(model, base.duplicate_m)
    return record


def _set(model: HisTrackMap, duplicate_m: float) -> None:
    model.config = dataclasses.replace(model.config, duplicate_m=duplicate_m)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", choices=("nuscenes", "av2"), default="nuscenes")
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--source", choices=("images", "oracle"), default="images")
    parser.add_argument("--duplicate-m", type=float, default=None)
    parser.add_argument("--inherit-m", type=float, default=None)
    parser.add_argument("--label", default="")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache", type=Path, default=Path(".cache/histrackmap"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/issue25-tracks.json"))
    args = parser.parse_args(argv)
    record = run(args)
    from histrackmap.fileio import atomic_write_json

    records = json.loads(args.out.read_text()) if args.out.exists() else []
    records = [r for r in records if (r["label"], r["dataset"]) != (record["label"], record["dataset"])] + [record]
    atomic_write_json(args.out, records, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
