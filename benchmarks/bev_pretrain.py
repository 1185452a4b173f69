"""How well does the BEV encoder see the map? Stage 1 (BEV pre-training) measured on held-out frames.

    .venv/bin/python benchmarks/bev_pretrain.py --dataset nuscenes --steps 600 [--pillars ground|bevformer]
                                                [--save FILE.safetensors] [--out DIR]

Trains the tiny network's encoder and seg head from scratch with the demo's stage-1 rules (lr 2e-3,
backbone gradients on every clip frame, one clip per step) and scores the BEV segmentation of the demo
val frames (never trained on) every `--val-every` steps: IoU per class at probability 0.5 on the seg
head's grid (0.6 m cells). `--pillars` picks the pillar heights of the spatial cross-attention:
`bevformer` (the paper preset's 4 bin centres of z in [-3, 5] m) or `ground` (the tiny preset's, around
the road surface). `--save` keeps the encoder as a checkpoint for `benchmarks/ceilings.py --source
frozen --encoder FILE`. Appends `{label, curve}` to `<out>/bev_pretrain.json`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.ceilings import demo_scenes  # noqa: E402
from histrackmap.model.config import ModelConfig  # noqa: E402
from histrackmap.training.data import SceneFrameCache, TrainingScene  # noqa: E402
from histrackmap.model.inputs import ego_motion_between, inputs_from_images  # noqa: E402
from histrackmap.model.model import HisTrackMap, TrackState  # noqa: E402
from histrackmap.training.schedule import TrainConfig  # noqa: E402
from histrackmap.training.training import train  # noqa: E402
from histrackmap.types import MapClass  # noqa: E402

PILLARS = {"bevformer": ModelConfig().pillar_heights_m, "ground": ModelConfig.tiny().pillar_heights_m}


@torch.no_grad()
def seg_iou(model: HisTrackMap, cache: SceneFrameCache) -> dict[str, float]:
    """IoU per class of the seg head (p >= 0.5) on every frame of `cache`, scenes in frame order with
    the BEV memory as at inference."""
    was_training = model.training
    model.eval()
    inter = torch.zeros(3)
    union = torch.zeros(3)
    for scene_index, scene in enumerate(cache.scenes):
        state = TrackState.empty(model.config)
        previous = None
        for position in range(len(scene.frames)):
            frame = cache.frame(scene_index, position)
            inputs = inputs_from_images(frame.images, ego_motion_between(frame.local2global, previous))
            _, bev = model.encode(inputs, state, backbone_grad=False)
            predicted = model.seg_head(bev).sigmoid() >= 0.5
            truth = frame.targets.seg >= 0.5
            inter += (predicted & truth).flatten(1).sum(1).float()
            union += (predicted | truth).flatten(1).sum(1).float()
            state = state.with_memory(bev)
            previous = frame.local2global
    model.train(was_training)
    names = [MapClass(k).label for k in range(3)]
    ious = {f"iou_{name}": float(inter[k] / union[k].clamp(min=1)) for k, name in enumerate(names)}
    ious["mIoU"] = sum(ious.values()) / 3
    return ious


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", choices=("nuscenes", "av2"), default="nuscenes")
    parser.add_argument("--pillars", choices=sorted(PILLARS), default="ground")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--val-every", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--save", type=Path, default=None)
    parser.add_argument("--cache", type=Path, default=Path(".cache/histrackmap"))
    parser.add_argument("--out", type=Path, default=Path("out/benchmarks/ceilings"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    train_paths, val_paths, root = demo_scenes(args.cache, args.dataset)
    config = dataclasses.replace(ModelConfig.tiny(rig=args.dataset), pillar_heights_m=PILLARS[args.pillars])
    torch.manual_seed(args.seed)
    model = HisTrackMap(config)
    train_cache = SceneFrameCache([TrainingScene.from_files(f, g) for f, g in train_paths], root, config)
    val_cache = SceneFrameCache([TrainingScene.from_files(f, g) for f, g in val_paths], root, config)
    started = time.perf_counter()
    curve: list[dict[str, Any]] = []

    def validation(network: HisTrackMap) -> dict[str, Any]:
        point = {"step": (len(curve) + 1) * args.val_every, "seconds": round(time.perf_counter() - started, 1),
                 **{k: round(v, 4) for k, v in seg_iou(network, val_cache).items()}}
        curve.append(point)
        logging.info("seg IoU on val: %s", point)
        return {}

    schedule = TrainConfig.for_stage(1, steps=args.steps, clips_per_step=1, lr=args.lr, warmup_steps=100,
                                     backbone_grad_frames="all", seed=args.seed + 1, save_every=args.steps,
                                     val_every=args.val_every, log_every=50)
    with tempfile.TemporaryDirectory() as folder:
        out = Path(args.save) if args.save else Path(folder) / "m.safetensors"
        train(model, train_cache, schedule, out, fingerprint="bev-pretrain", validation=validation)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "bev_pretrain.json"
    records = json.loads(path.read_text()) if path.exists() else []
    records.append({"dataset": args.dataset, "pillars": args.pillars, "heights_m": list(PILLARS[args.pillars]),
                    "steps": args.steps, "lr": args.lr, "seed": args.seed, "curve": curve})
    path.write_text(json.dumps(records, indent=1))
    print(f"{args.dataset} pillars {args.pillars}: {curve[-1]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
