"""Train HisTrackMap on extracted scenes: `python -m histrackmap.training.train --help`.

Data: `--extracted DIR` (what `python -m pipelines extract --out DIR` writes: `<scene>/frames.parquet`
and `gt_instances.parquet` with `gt_track_id` filled) and `--dataroot PATH`, the dataset root the
frames' `image_path`s are relative to. Stages and schedules: `histrackmap.training.schedule`; the loop:
`histrackmap.training.training`. `--init` starts a stage from another checkpoint's weights; `--resume`
continues an interrupted run saved at `--out` (weights, optimizer, RNG, step), the same stage and
configuration only. `--val-extracted` scores the network on held-out scenes every `--val-every`
steps with the project's metrics (mAP, optionally C-mAP and G-mAP).

At scale: `torchrun --nproc-per-node N -m histrackmap.training.train ... --device cuda` trains on N
processes (DistributedDataParallel; gloo on CPU, NCCL on GPUs, one GPU per process): each takes
`--clips-per-step` clips of every step (the global batch is N times that), rank 0 logs, validates
and writes the checkpoint, and `--resume` restores every rank's random state (same N only).
`--loader-workers` decodes clips in DataLoader processes; `--precision bf16` runs the forward
passes under autocast; `--epochs` states the schedule as the paper does (one epoch = every
training frame once as a clip's first frame; the log and the sidecar give epochs next to steps).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from histrackmap.model.checkpoint import CheckpointError, load_checkpoint, training_state_config, training_state_path
from histrackmap.model.config import ModelConfig
from histrackmap.training.data import SceneFrameCache, data_fingerprint, find_scene_folders, load_scenes
from histrackmap.training.loader import EpochPlan
from histrackmap.model.model import HisTrackMap
from histrackmap.training.parallel import Parallel
from histrackmap.training.schedule import BACKBONE_GRAD_FRAMES, PRECISIONS, TrainConfig
from histrackmap.training.training import train
from histrackmap.types import ROI_60X30, Roi

log = logging.getLogger(__name__)

METRIC_CHOICES = ("map", "cmap", "gmap")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m histrackmap.training.train",
        description="Train HisTrackMap on extracted scenes (<extracted>/<scene>/frames.parquet + gt_instances.parquet) "
                    "with the camera images under --dataroot. Writes OUT (.safetensors weights), its JSON sidecar "
                    "(config, data fingerprint, training config, validation curve) and OUT's .train.safetensors "
                    "(optimizer state, for --resume). Stages (MapTracker's): 1 BEV pre-training (segmentation "
                    "only), 2 decoder warm-up (BEV frozen, full prior fusion), 3 joint fine-tuning (BEV prior only).")
    data = parser.add_argument_group("data")
    data.add_argument("--extracted", required=True, type=Path, metavar="DIR",
                      help="folder of extracted scenes (python -m pipelines extract --out DIR)")
    data.add_argument("--dataroot", required=True, type=Path, metavar="PATH",
                      help="dataset root the frames' image_path are relative to")
    data.add_argument("--out", required=True, type=Path, metavar="FILE.safetensors", help="checkpoint to write")
    data.add_argument("--roi", type=Roi.parse, default=ROI_60X30, metavar="XxY",
                      help="region of interest the scenes were extracted with: 60x30 (default) or 100x50")
    model = parser.add_argument_group("model")
    model.add_argument("--config", choices=("tiny", "paper"), default="tiny",
                       help="model size (default: %(default)s; paper needs a GPU)")
    model.add_argument("--rig", choices=("nuscenes", "av2"), default=None,
                       help="camera rig preset (image size): default from the extracted scenes' dataset")
    model.add_argument("--init", type=Path, default=None, metavar="CKPT",
                       help="start from this checkpoint's weights (e.g. the previous stage)")
    model.add_argument("--resume", action="store_true", help="continue the run saved at --out (same stage and config)")
    model.add_argument("--backbone-weights", type=Path, default=None, metavar="FILE",
                       help="initialise the image backbone from a local torchvision ResNet state dict (.safetensors, "
                            "or a torch.save'd state dict read with weights_only); its batch norms are frozen and "
                            "the backbone lr multiplier defaults to 0.1 (MapTracker's). Nothing is downloaded")
    schedule = parser.add_argument_group("schedule (defaults: MapTracker's, per stage)")
    schedule.add_argument("--stage", type=int, choices=(1, 2, 3), default=3,
                          help="1: BEV pre-training, 2: decoder warm-up, 3: joint fine-tuning (default: %(default)s)")
    length = schedule.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=1000, help="optimiser steps (default: %(default)s)")
    length.add_argument("--epochs", type=float, default=None,
                        help="train this many epochs instead (an epoch: every training frame once as a clip's first "
                             "frame; steps = epochs x frames / global batch, rounded up)")
    schedule.add_argument("--clips-per-step", type=int, default=None,
                          help="clips averaged per step and process (default per stage: 1 / 6 / 2, MapTracker's "
                               "clips per GPU); the global batch is this times the number of processes")
    schedule.add_argument("--lr", type=float, default=5e-4, help="AdamW learning rate (default: %(default)s)")
    schedule.add_argument("--min-lr-ratio", type=float, default=None,
                          help="cosine floor as a fraction of --lr (default per stage: 5e-2 / 0.95 / 3e-3)")
    schedule.add_argument("--warmup-steps", type=int, default=500,
                          help="linear warm-up from lr/3 (at most a tenth of the run; default: %(default)s)")
    schedule.add_argument("--backbone-lr-mult", type=float, default=None,
                          help="image backbone lr multiplier (default 1 for a backbone trained from scratch, 0.1 "
                               "with --backbone-weights, MapTracker's for its ImageNet-pretrained one)")
    schedule.add_argument("--backbone-grad", choices=BACKBONE_GRAD_FRAMES, default=None,
                          help="clip frames whose loss trains the image backbone (default: last; stage 1: first_last)")
    schedule.add_argument("--pose-noise-t", type=float, default=0.25, metavar="M",
                          help="training pose noise on the track propagation, metres per axis (default: %(default)s)")
    schedule.add_argument("--pose-noise-r", type=float, default=0.08, metavar="RAD",
                          help="training pose noise on the track propagation, yaw radians (default: %(default)s)")
    schedule.add_argument("--save-every", type=int, default=200, help="checkpoint period in steps (default: %(default)s)")
    schedule.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    val = parser.add_argument_group("validation")
    val.add_argument("--val-extracted", type=Path, default=None, metavar="DIR",
                     help="held-out extracted scenes to score during training")
    val.add_argument("--val-dataroot", type=Path, default=None, metavar="PATH",
                     help="their dataset root (default: --dataroot)")
    val.add_argument("--val-every", type=int, default=0, help="validate every N steps (0: at the end only)")
    val.add_argument("--val-metrics", default="map", help="comma-separated of map,cmap,gmap (default: %(default)s)")
    run = parser.add_argument_group("run")
    run.add_argument("--device", default="cpu",
                     help="torch device: cpu or cuda (under torchrun each process takes cuda:<LOCAL_RANK>; "
                          "default: %(default)s)")
    run.add_argument("--precision", choices=PRECISIONS, default="fp32",
                     help="fp32 (default, MapTracker's) or bf16 (forward passes under torch.autocast; for GPUs)")
    run.add_argument("--loader-workers", type=int, default=0, metavar="N",
                     help="DataLoader processes decoding clips ahead of the step (images read, resized, targets "
                          "built; nothing kept in memory). 0 (default): decode in the training process and keep "
                          "each decoded frame")
    run.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    run.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def initial_model(args: argparse.Namespace, rig: str, device: torch.device) -> HisTrackMap:
    if args.resume:  # the training state is whole even where a kill left the weights file newer than its sidecar
        state = training_state_path(args.out)
        config = training_state_config(state) if state.is_file() else None
        # `train(resume=True)` reads the state's weights with its optimizer; here only its config
        return HisTrackMap(config).to(device) if config is not None else load_checkpoint(args.out, device=device)[0]
    if args.init is not None:
        return load_checkpoint(args.init, device=device)[0]
    torch.manual_seed(args.seed)
    preset = ModelConfig.tiny if args.config == "tiny" else ModelConfig.paper
    config = preset(args.roi, rig=rig)
    if args.backbone_weights is None:
        return HisTrackMap(config).to(device)
    from histrackmap.model.pretrained import load_torchvision_resnet

    model = HisTrackMap(dataclasses.replace(config, backbone_norm="frozen_batch"))
    count = load_torchvision_resnet(model.backbone.resnet, args.backbone_weights)
    log.info("backbone initialised from %s (%d tensors)", args.backbone_weights, count)
    return model.to(device)


def train_config(args: argparse.Namespace) -> TrainConfig:
    lr_mult = args.backbone_lr_mult if args.backbone_lr_mult is not None else (
        0.1 if args.backbone_weights is not None else 1.0)
    overrides = {"steps": args.steps, "lr": args.lr, "warmup_steps": args.warmup_steps,
                 "backbone_lr_mult": lr_mult, "pose_noise_t_m": args.pose_noise_t,
                 "pose_noise_r_rad": args.pose_noise_r, "save_every": args.save_every, "seed": args.seed,
                 "val_every": args.val_every, "precision": args.precision}
    for name, value in (("clips_per_step", args.clips_per_step), ("min_lr_ratio", args.min_lr_ratio),
                        ("backbone_grad_frames", args.backbone_grad)):
        if value is not None:
            overrides[name] = value
    return TrainConfig.for_stage(args.stage, **overrides)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    metrics = tuple(m.strip() for m in args.val_metrics.split(",") if m.strip())
    try:
        parallel = Parallel.from_environment(args.device)
    except (ValueError, RuntimeError) as error:
        logging.basicConfig(format="%(levelname)s %(name)s: %(message)s")
        log.error("%s", error)
        return 2
    level = logging.DEBUG if args.verbose else logging.INFO
    rank = f" [rank {parallel.rank}]" if parallel.distributed else ""
    logging.basicConfig(level=level if parallel.is_main else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s" + rank + ": %(message)s")
    try:
        code = _run(args, parallel, metrics)
        if code == 0:  # leave together: a rank whose peer tore the gloo group down first can abort (SIGABRT)
            parallel.barrier()
        return code
    finally:
        parallel.close()


def _run(args: argparse.Namespace, parallel: Parallel, metrics: tuple[str, ...]) -> int:
    device = parallel.device
    try:
        if any(m not in METRIC_CHOICES for m in metrics):
            raise ValueError(f"--val-metrics: choose from {', '.join(METRIC_CHOICES)}, got {args.val_metrics!r}")
        if args.loader_workers < 0:
            raise ValueError(f"--loader-workers must be >= 0, got {args.loader_workers}")
        config = train_config(args)
        folders = find_scene_folders(args.extracted)
        scenes = load_scenes(args.extracted)
        if not scenes:
            raise ValueError(f"{args.extracted}: no extracted scene has frames")
        if args.epochs is not None:
            plan = EpochPlan.of([len(s.frames) for s in scenes], config.clips_per_step, parallel.world_size)
            config = dataclasses.replace(config, steps=plan.steps_for(args.epochs))
        rig = args.rig or scenes[0].frames[0].dataset
        model = initial_model(args, rig, device)
        if model.config.roi != args.roi:
            raise ValueError(f"the checkpoint's ROI {model.config.roi.name} differs from --roi {args.roi.name}")
        validation = None
        if args.val_extracted is not None:
            from histrackmap.training.validation import ValidationScenes, validate

            held_out = ValidationScenes.load(args.val_extracted, args.val_dataroot or args.dataroot)

            def validation(network: HisTrackMap) -> dict:
                return validate(network, held_out, metrics=metrics, device=device)
    except (FileNotFoundError, ValueError, CheckpointError) as error:  # PretrainedWeightsError is a ValueError
        log.error("%s", error)
        return 2
    cache = SceneFrameCache(scenes, args.dataroot, model.config, keep=args.loader_workers == 0)
    log.info("training %s (%s, %dx%d images) on %d scene(s), %d frames, stage %d, %d steps x %d clips x %d "
             "process(es)", args.out, model.config.name, model.config.image_height, model.config.image_width,
             len(scenes), sum(len(s.frames) for s in scenes), config.stage, config.steps, config.clips_per_step,
             parallel.world_size)
    try:
        train(model, cache, config, args.out, fingerprint=data_fingerprint(folders), resume=args.resume,
              validation=validation, loader_workers=args.loader_workers, parallel=parallel)
    except CheckpointError as error:
        log.error("%s", error)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["build_parser", "main", "train_config"]
