"""Which part bounds the demo network? The decoder's learning curve on three BEVs (issue 16).

    .venv/bin/python benchmarks/ceilings.py --dataset nuscenes --source oracle --steps 600 [--variant NAME]
                                            [--encoder CHECKPOINT] [--val-every 100] [--out DIR]

Sources of the BEV the decoder reads (the decoder and the prior fusion train from scratch, stage 2
rules: the BEV parts frozen, vector losses only):

- `oracle`: the GT raster as `F_bev` (`histrackmap.training.features.oracle_features`): what the
  decoder reaches with a perfect encoder;
- `frozen`: the learned encoder of `--encoder` (default: the shipped demo network of the rig),
  its `(pv0, F_bev)` computed once per frame (`encode_frames`);
- `full` is the whole network's curve, which `benchmarks/learning.py` measures (the train stage).

`--variant` picks a decoder / training variant (`VARIANTS`) so that each design change is measured
against the same BEV. Every validation point (step, seconds, pooled mAP / C-mAP / G-mAP with per-class
APs, on the demo val scenes the network never trains on, its own track ids) is appended to
`<out>/ceilings.json`; `<out>/ceilings.png` draws every run of the file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from histrackmap.model.config import ModelConfig  # noqa: E402
from histrackmap.training.data import SceneFrameCache, TrainingScene  # noqa: E402
from histrackmap.training.features import encode_frames, oracle_frames  # noqa: E402
from histrackmap.model.inputs import SceneFrame  # noqa: E402
from histrackmap.model.model import EncodedFrame, HisTrackMap  # noqa: E402
from histrackmap.training.losses import LossConfig  # noqa: E402
from histrackmap.training.schedule import TrainConfig  # noqa: E402
from histrackmap.training.training import train  # noqa: E402
from histrackmap.training.validation import ValidationScenes, validate  # noqa: E402

log = logging.getLogger("ceilings")

PAPER_DECODER = {"decoder_point_window": 0, "decoder_segment_init": False, "track_reference_margin": 0.0}
VARIANTS: dict[str, dict[str, Any]] = {
    # name: ModelConfig overrides of the tiny preset (whose decoder is "demo")
    "baseline": PAPER_DECODER,  # MapTracker's decoder head at the tiny size
    "point3": {**PAPER_DECODER, "decoder_point_window": 3},
    "point3-seg": {**PAPER_DECODER, "decoder_point_window": 3, "decoder_segment_init": True},
    "demo": {},  # the tiny preset: point3-seg plus the track-reference margin
    "demo-o2m": {"aux_queries": 300, "aux_repeats": 6},
    "demo-resample": {"track_reference_resample": True},  # track references cut to the ROI and resampled
    # issue 25 item 2: detection queries seeded from a dense BEV line head (`histrackmap.model.seeding`)
    "demo-seed": {"seed_per_class": 20},
    "demo-seed10": {"seed_per_class": 10},
    "demo-seed-r3": {"seed_per_class": 20, "seed_radius": 3},
    "demo-seed-12m": {"seed_per_class": 20, "seed_length_m": 12.0},
    "demo-l4": {"decoder_layers": 4},  # deeper iterative refinement (MapTracker: 6 layers)
    "demo-l4-seed": {"decoder_layers": 4, "seed_per_class": 20},
    "demo-w5": {"decoder_point_window": 5},
    "demo-margin": {"decoder_point_margin": 0.05},  # the ROI's edge inside the sigmoid's range
    # issue 25 item 2: polyline denoising groups (`histrackmap.model.denoising`)
    "demo-dn3": {"denoise_groups": 3},
    "demo-dn3-small": {"denoise_groups": 3, "denoise_shift_m": 0.75, "denoise_point_m": 0.25},
}
SHIPPED = Path(__file__).resolve().parents[1] / "histrackmap" / "model" / "weights"


ScenePaths = list[tuple[Path, Path]]  # (frames, gt_instances) per scene


def demo_scenes(cache_dir: Path, dataset: str) -> tuple[ScenePaths, ScenePaths, Path]:
    """The demo's train and val scenes of `dataset` (extracted through the cached DAG: their frames and
    GT files, in scene order) and the image root."""
    from pipelines.cache import ArtifactStore
    from pipelines.dag import RunPlan, run_plan
    from pipelines.executor import SyncExecutor
    from pipelines.stages.demo_data import demo_datasets, run_demo_data
    from pipelines.stages.extract import FRAMES_FILE
    from pipelines.stages.gt_tracks import GT_FILE
    from pipelines.training import scene_pairs

    store = ArtifactStore(cache_dir)
    demo = run_demo_data(store, 0)
    out = []
    for split in ("train", "val"):
        ref = next(d for d in demo_datasets(demo, split) if d.dataset == dataset)
        pairs = scene_pairs(run_plan(RunPlan(datasets=(ref,)), store, SyncExecutor(), progress=False))
        pairs = sorted(pairs, key=lambda pair: str(pair[0].meta.get("scene_id")))
        out.append([(e.file(FRAMES_FILE), g.file(GT_FILE)) for e, g in pairs])
        root = ref.root_path
    return out[0], out[1], root


def by_frame(cache: SceneFrameCache, features: dict) -> Callable[[SceneFrame], EncodedFrame]:
    """Look `features` (keyed by frame key) up by a validation frame's scene id and frame index."""
    index = {(scene.scene_id, scene.frames[p].frame_index): (s, p) for s, scene in enumerate(cache.scenes)
             for p in range(len(scene.frames))}
    return lambda frame: features[index[(frame.scene_id, frame.frame_index)]]


def run(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    train_paths, val_paths, root = demo_scenes(args.cache, args.dataset)
    train_scenes = [s for s in (TrainingScene.from_files(f, g) for f, g in train_paths) if s.frames]
    val_scenes = [s for s in (TrainingScene.from_files(f, g) for f, g in val_paths) if s.frames]
    base = ModelConfig.tiny(rig=args.dataset)
    encoder = None
    if args.source == "frozen":  # the encoder's own geometry (pillar heights), the variant's decoder
        from histrackmap.model.checkpoint import load_checkpoint

        encoder, _ = load_checkpoint(args.encoder or SHIPPED / f"demo-{args.dataset}.safetensors")
        base = dataclasses.replace(base, pillar_heights_m=encoder.config.pillar_heights_m)
    config = dataclasses.replace(base, **VARIANTS[args.variant])
    torch.manual_seed(args.seed)
    model = HisTrackMap(config)
    if encoder is not None:
        parts = ("backbone", "bev_encoder", "seg_head")
        model.load_state_dict({k: v for k, v in encoder.state_dict().items() if k.split(".")[0] in parts},
                              strict=False)
    train_cache = SceneFrameCache(train_scenes, root, config)
    val_cache = SceneFrameCache(val_scenes, root, config)
    started = time.perf_counter()
    if args.source == "oracle":
        train_features, val_features = oracle_frames(model, train_cache), oracle_frames(model, val_cache)
    else:
        train_features, val_features = encode_frames(model, train_cache), encode_frames(model, val_cache)
    feature_s = time.perf_counter() - started
    log.info("%s features of %d + %d frames in %.1f s", args.source, len(train_features), len(val_features), feature_s)
    val = ValidationScenes.from_files(val_paths, root)
    lookup = by_frame(val_cache, val_features)

    record = {"dataset": args.dataset, "source": args.source, "variant": args.variant, "steps": args.steps,
              "clips_per_step": args.clips, "clip_frames": args.clip_frames, "clip_span": args.clip_span or 10, "track_score": args.track_score, "track_gate": args.track_gate,
              "lr": args.lr, "seed": args.seed, "feature_seconds": round(feature_s, 1),
              "pose_noise": [args.pose_noise_t, args.pose_noise_r], "label": args.label or args.variant,
              "prior_fusion": not args.no_prior_fusion, "stage3_steps": args.stage3_steps,
              "encoder": str(args.encoder) if args.encoder else None,
              "overrides": VARIANTS[args.variant], "curve": [],
              "run_id": f"{args.dataset}-{args.source}-{args.label or args.variant}-{args.seed}-{time.time_ns()}"}
    train_started = time.perf_counter()

    def validation(network: HisTrackMap, stage: int = 2, features: Callable | None = lookup) -> dict[str, Any]:
        measured = validate(network, val, metrics=("map", "cmap", "gmap"), features=features)
        point = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in measured.items()}
        done = sum(1 for p in record["curve"] if p["stage"] == stage)
        offset = args.steps if stage == 3 else 0
        steps = args.stage3_steps if stage == 3 else args.steps
        record["curve"].append({"stage": stage, "step": offset + min((done + 1) * args.val_every, steps),
                                "seconds": round(time.perf_counter() - train_started, 1), **point})
        save(args.out, record)  # every point as measured: a run cut short keeps its curve
        return measured

    schedule = TrainConfig.for_stage(2, loss=LossConfig(track_gate=args.track_gate), steps=args.steps, clips_per_step=args.clips, lr=args.lr,
                                     warmup_steps=args.warmup, val_every=args.val_every, save_every=args.steps,
                                     log_every=50, seed=args.seed + 2, min_lr_ratio=args.min_lr_ratio,
                                     pose_noise_t_m=args.pose_noise_t, pose_noise_r_rad=args.pose_noise_r,
                                     prior_fusion=not args.no_prior_fusion, clip_frames=args.clip_frames,
                                     clip_span=args.clip_span or max(10, args.clip_frames), track_score=args.track_score)
    with tempfile.TemporaryDirectory() as folder:
        result = train(model, train_cache.with_features(train_features), schedule, Path(folder) / "m.safetensors",
                       fingerprint="ceiling", validation=validation)
        record["curve"][-1]["step"] = result.validation[-1]["step"]
        if args.stage3_steps:  # the joint stage after it, the encoder unfrozen: validated on the whole network
            joint = TrainConfig.for_stage(3, steps=args.stage3_steps, clips_per_step=1, lr=args.stage3_lr,
                                          warmup_steps=min(args.warmup, args.stage3_steps // 10),
                                          val_every=args.val_every, save_every=args.stage3_steps, log_every=50,
                                          seed=args.seed + 3, pose_noise_t_m=args.pose_noise_t,
                                          pose_noise_r_rad=args.pose_noise_r, prior_fusion=not args.no_prior_fusion)
            train(model, train_cache, joint, Path(folder) / "m3.safetensors", fingerprint="ceiling",
                  validation=lambda network: validation(network, 3, None))
        if args.save:
            from histrackmap.model.checkpoint import save_checkpoint

            save_checkpoint(args.save, model, data_fingerprint="ceiling", extra={"record": record["run_id"]})
    record["loss_tail"] = {k: round(sum(s[k] for s in result.steps[-20:]) / 20, 4) for k in ("class", "points")}
    save(args.out, record)
    return record


def save(out: Path, record: dict[str, Any]) -> None:
    """Put `record` into `<out>/ceilings.json` (replacing its earlier state: same run id) and redraw."""
    from histrackmap.fileio import atomic_write_json

    out.mkdir(parents=True, exist_ok=True)
    path = out / "ceilings.json"
    records = json.loads(path.read_text()) if path.exists() else []
    records = [r for r in records if r.get("run_id") != record["run_id"]] + [record]
    atomic_write_json(path, records, indent=1)
    plot(records, out / "ceilings.png")


def plot(records: list[dict[str, Any]], target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted({r["dataset"] for r in records})
    figure, axes = plt.subplots(len(datasets), 3, figsize=(15, 4 * len(datasets)), squeeze=False)
    for row, dataset in enumerate(datasets):
        for column, metric in enumerate(("mAP", "CmAP", "GmAP")):
            axis = axes[row][column]
            for record in (r for r in records if r["dataset"] == dataset):
                steps = [p["step"] for p in record["curve"]]  # stage 3 continues the step count
                style = {"oracle": ":", "frozen": "-", "full": "--"}.get(record["source"], "-")
                axis.plot(steps, [p[metric] for p in record["curve"]], style, marker="o", markersize=3,
                          label=f"{record['source']} {record['label']}")
            axis.set_title(f"{dataset}: {metric} (demo val)")
            axis.set_xlabel("decoder steps")
            axis.set_ylim(0, 1)
            axis.grid(alpha=0.3)
            axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(target, dpi=90)
    plt.close(figure)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", choices=("nuscenes", "av2"), default="nuscenes")
    parser.add_argument("--source", choices=("oracle", "frozen"), default="oracle")
    parser.add_argument("--variant", choices=sorted(VARIANTS), default="baseline")
    parser.add_argument("--label", default="")
    parser.add_argument("--encoder", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--clips", type=int, default=6)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--clip-frames", type=int, default=5, help="frames per clip (of a 10-frame window)")
    parser.add_argument("--clip-span", type=int, default=0, help="the window a clip's frames come from (0: 10)")
    parser.add_argument("--track-gate", type=float, default=0.0, help="LossConfig.track_gate (0: off, MapTracker)")
    parser.add_argument("--track-score", type=float, default=0.4, help="training: the score a query needs to be propagated")
    parser.add_argument("--min-lr-ratio", type=float, default=0.95)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--pose-noise-t", type=float, default=0.25)
    parser.add_argument("--pose-noise-r", type=float, default=0.08)
    parser.add_argument("--val-every", type=int, default=100)
    parser.add_argument("--stage3-steps", type=int, default=0, help="joint steps after the decoder's (0: none)")
    parser.add_argument("--stage3-lr", type=float, default=5e-4)
    parser.add_argument("--no-prior-fusion", action="store_true", help="the paper's ablation baseline")
    parser.add_argument("--save", type=Path, default=None, help="keep the trained network (.safetensors)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=Path(".cache/histrackmap"))
    parser.add_argument("--out", type=Path, default=Path("out/benchmarks/ceilings"))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    record = run(args)
    final = record["curve"][-1]
    print(f"{args.dataset} {args.source} {record['label']}: step {final['step']} ({final['seconds']:.0f} s) "
          f"mAP {final['mAP']:.3f} C-mAP {final['CmAP']:.3f} G-mAP {final['GmAP']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
