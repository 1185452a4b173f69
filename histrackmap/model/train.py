"""Clip-based training of HisTrackMap on extracted scenes (`python -m histrackmap.model.train --help`).

Data: an extracted dataset, i.e. folders `<extracted>/<scene_id>/` holding `frames.parquet` and
`gt_instances.parquet` (what `python -m pipelines extract` writes; `gt_track_id` filled so that track
queries can be supervised), plus the dataset root the frames' `image_path`s are relative to.

A step trains on one clip: `clip_frames` (5) frames of one scene, sorted, sampled from a window of
`clip_span` (10) consecutive frames (MapTracker). The clip starts with an empty track state; per
frame the network runs, the loss is taken (`losses.frame_loss`), and the next state keeps the
queries the assignment gives (matched detection queries are born, tracks whose GT instance is still
there continue), with gradients through the track queries over the clip. The clip's mean loss is
back-propagated once. AdamW, lr 5e-4 (backbone x 0.1), weight decay 0.01, gradient norm clipped at
35, linear warm-up then cosine decay (MapTracker).

Stages (model.md): 1 = BEV pre-training (segmentation loss only; decoder and fusion frozen);
2 = decoder warm-up (backbone, BEV encoder and seg head frozen; full prior fusion);
3 = joint fine-tuning (everything; BEV prior only). `--init` starts a stage from another
checkpoint's weights; `--resume` continues an interrupted run from `--out` (weights, optimizer,
RNG, step).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import torch

from data_specs import frames as frames_spec
from data_specs import gt_instances as gt_spec
from data_specs.common import points_to_list, read_table
from histrackmap.model.checkpoint import (
    load_checkpoint, load_training_state, save_checkpoint, sha256_file, training_state_path,
)
from histrackmap.model.config import ModelConfig
from histrackmap.model.inputs import SceneFrame, frame_inputs, scene_frames
from histrackmap.model.losses import LossConfig, frame_loss
from histrackmap.model.model import FrameInputs, HisTrackMap, Selection, TrackState
from histrackmap.model.targets import FrameTargets, build_targets
from histrackmap.types import Roi

log = logging.getLogger(__name__)

FRAMES_FILE = "frames.parquet"
GT_FILE = "gt_instances.parquet"
Clip = list[tuple[FrameInputs, FrameTargets]]


@dataclass(frozen=True)
class TrainConfig:
    stage: int = 3
    steps: int = 1000
    lr: float = 5e-4
    backbone_lr_mult: float = 0.1
    weight_decay: float = 1e-2
    grad_clip: float = 35.0
    warmup_steps: int = 500
    min_lr_ratio: float = 3e-3
    clip_frames: int = 5
    clip_span: int = 10
    seed: int = 0
    log_every: int = 10
    save_every: int = 200
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        if self.stage not in (1, 2, 3):
            raise ValueError(f"TrainConfig.stage must be 1, 2 or 3, got {self.stage}")
        if self.steps < 1 or self.clip_frames < 1 or self.clip_span < self.clip_frames:
            raise ValueError("TrainConfig needs steps >= 1 and clip_span >= clip_frames >= 1")


# ---- data -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainingScene:
    """One extracted scene: its frames (in order) and GT rows grouped per frame."""

    folder: Path
    frames: list[SceneFrame]
    gt_polylines: dict[int, list[np.ndarray]]
    gt_classes: dict[int, np.ndarray]
    gt_track_ids: dict[int, np.ndarray]

    @classmethod
    def load(cls, folder: Path) -> "TrainingScene":
        frames = read_table(folder / FRAMES_FILE, validate=frames_spec.validate)
        gt = read_table(folder / GT_FILE, validate=gt_spec.validate)
        frame_of = gt.column("frame_index").to_numpy()
        polylines = points_to_list(gt.column("points"))
        classes = gt.column("class_id").to_numpy().astype(np.int64)
        ids = pc.fill_null(gt.column("gt_track_id"), -1).to_numpy().astype(np.int64)
        if len(gt) and (ids < 0).all():
            log.warning("%s: gt_track_id is null: track queries cannot be supervised (extract with track ids)",
                        folder)
        by_frame: dict[int, np.ndarray] = {int(f): np.flatnonzero(frame_of == f) for f in np.unique(frame_of)}
        return cls(folder=folder, frames=scene_frames(frames),
                   gt_polylines={f: [polylines[k] for k in rows] for f, rows in by_frame.items()},
                   gt_classes={f: classes[rows] for f, rows in by_frame.items()},
                   gt_track_ids={f: ids[rows] for f, rows in by_frame.items()})

    def targets(self, config: ModelConfig, frame_index: int) -> FrameTargets:
        return build_targets(config, self.gt_polylines.get(frame_index, []),
                             self.gt_classes.get(frame_index, np.zeros(0, dtype=np.int64)),
                             self.gt_track_ids.get(frame_index))


def find_scene_folders(extracted: Path) -> list[Path]:
    """Folders under `extracted` (itself or one level down) holding frames + gt_instances Parquet."""
    extracted = Path(extracted)
    candidates = [extracted] + sorted(p for p in extracted.iterdir() if p.is_dir()) if extracted.is_dir() else []
    folders = [p for p in candidates if (p / FRAMES_FILE).is_file() and (p / GT_FILE).is_file()]
    if not folders:
        raise FileNotFoundError(f"{extracted}: no <scene>/{FRAMES_FILE} + {GT_FILE} found (run `pipelines extract`)")
    return folders


def data_fingerprint(folders: Sequence[Path]) -> str:
    """sha256 over the (folder name, frames sha256, gt sha256) of every training scene."""
    digest = hashlib.sha256()
    for folder in sorted(folders, key=lambda p: p.name):
        digest.update(f"{folder.name}:{sha256_file(folder / FRAMES_FILE)}:{sha256_file(folder / GT_FILE)}\n".encode())
    return digest.hexdigest()


def sample_clip(num_frames: int, rng: np.random.Generator, clip_frames: int, clip_span: int) -> list[int]:
    """Sorted positions of a clip: the window's first frame plus `clip_frames - 1` others of the window."""
    span = min(clip_span, num_frames)
    count = min(clip_frames, span)
    start = int(rng.integers(0, num_frames - span + 1))
    others = rng.choice(np.arange(start + 1, start + span), size=count - 1, replace=False) if count > 1 else []
    return sorted([start, *map(int, others)])


def clip_examples(scene: TrainingScene, positions: Sequence[int], dataroot: Path, config: ModelConfig,
                  device: torch.device | None = None) -> Clip:
    clip: Clip = []
    previous = None
    for position in positions:
        frame = scene.frames[position]
        clip.append((frame_inputs(frame, dataroot, config, previous, device=device),
                     scene.targets(config, frame.frame_index).to(device)))
        previous = frame.local2global
    return clip


# ---- optimisation -----------------------------------------------------------------------------------
def apply_stage(model: HisTrackMap, stage: int, loss: LossConfig) -> LossConfig:
    """Freeze / switch what the stage trains; returns the stage's loss config."""
    for parameter in model.parameters():
        parameter.requires_grad_(True)
    frozen: list[torch.nn.Module] = []
    if stage == 1:
        frozen = [model.decoder, model.prior_fusion]
        loss = dataclasses.replace(loss, use_vector_loss=False, use_seg_loss=True)
    elif stage == 2:
        frozen = [model.backbone, model.bev_encoder, model.seg_head]
        model.set_prior_fusion(use_class_embedding=True, use_pv_prior=True, use_bev_prior=True)
        loss = dataclasses.replace(loss, use_vector_loss=True, use_seg_loss=False)
    else:
        model.set_prior_fusion(use_class_embedding=True, use_pv_prior=False, use_bev_prior=True)
        loss = dataclasses.replace(loss, use_vector_loss=True, use_seg_loss=True)
    for module in frozen:
        for parameter in module.parameters():
            parameter.requires_grad_(False)
    return loss


def build_optimizer(model: HisTrackMap, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW with the backbone at `backbone_lr_mult` x lr (all parameters registered, frozen or not)."""
    backbone = [p for p in model.backbone.parameters()]
    backbone_ids = {id(p) for p in backbone}
    others = [p for p in model.parameters() if id(p) not in backbone_ids]
    return torch.optim.AdamW([
        {"params": backbone, "lr": config.lr * config.backbone_lr_mult, "lr_mult": config.backbone_lr_mult},
        {"params": others, "lr": config.lr, "lr_mult": 1.0},
    ], lr=config.lr, weight_decay=config.weight_decay)


def lr_factor(step: int, config: TrainConfig) -> float:
    """Linear warm-up from 1/3 (MapTracker) over `warmup_steps` (at most a tenth of the run), then
    cosine decay down to `min_lr_ratio`."""
    warmup = min(config.warmup_steps, max(config.steps // 10, 0))
    if warmup and step < warmup:
        return 1.0 / 3.0 + (1.0 - 1.0 / 3.0) * step / warmup
    progress = (step - warmup) / max(1, config.steps - warmup)
    return config.min_lr_ratio + (1.0 - config.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def selection_from_assignment(assigned_queries: np.ndarray, assigned_gts: np.ndarray, num_detection: int,
                              num_tracks: int, targets: FrameTargets) -> tuple[Selection, np.ndarray]:
    """Training's track selection: assigned detection queries are born, assigned tracks continue."""
    keep_detection = np.zeros(num_detection, dtype=bool)
    keep_track = np.zeros(num_tracks, dtype=bool)
    is_det = assigned_queries < num_detection
    keep_detection[assigned_queries[is_det]] = True
    keep_track[assigned_queries[~is_det] - num_detection] = True
    gt_of_query = dict(zip(assigned_queries[is_det].tolist(), assigned_gts[is_det].tolist()))
    newborn = np.flatnonzero(keep_detection)
    newborn_ids = np.array([targets.track_ids[gt_of_query[int(q)]] for q in newborn], dtype=np.int64)
    return Selection(keep_detection, keep_track), newborn_ids


def clip_loss(model: HisTrackMap, clip: Clip, loss_config: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean loss over the clip's frames, with the track state carried through the clip."""
    state = TrackState.empty(model.config, device=clip[0][0].images.device)
    total = clip[0][0].images.new_zeros(())
    parts: dict[str, float] = {}
    for inputs, targets in clip:
        output = model.run_frame(inputs, state, with_seg=loss_config.use_seg_loss)
        result = frame_loss(output.decoder, output.seg_logits, output.num_detection, state.gt_track_ids,
                            targets, loss_config)
        total = total + result.total
        for key, value in result.parts.items():
            parts[key] = parts.get(key, 0.0) + value / len(clip)
        selection, newborn_ids = selection_from_assignment(result.assignment.query_index, result.assignment.gt_index,
                                                           output.num_detection, len(state), targets)
        state, _ = model.next_state(output, selection, keep_graph=True, newborn_gt_ids=newborn_ids)
    return total / len(clip), parts


def train_step(model: HisTrackMap, optimizer: torch.optim.Optimizer, clip: Clip, loss_config: LossConfig,
               grad_clip: float) -> dict[str, float]:
    """One optimisation step on one clip; returns the loss parts (before the step)."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    loss, parts = clip_loss(model, clip, loss_config)
    if loss.requires_grad:
        loss.backward()
        trainable = [p for p in model.parameters() if p.requires_grad]
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(trainable, grad_clip)
        optimizer.step()
    return parts


def train(model: HisTrackMap, scenes: list[TrainingScene], dataroot: Path, config: TrainConfig, out: Path, *,
          fingerprint: str, resume: bool = False, device: torch.device | None = None) -> list[dict[str, float]]:
    """Train for `config.steps` clips, checkpointing to `out` every `save_every` steps and at the end."""
    scenes = [s for s in scenes if s.frames]
    if not scenes:
        raise ValueError("no training scene has frames")
    loss_config = apply_stage(model, config.stage, config.loss)
    optimizer = build_optimizer(model, config)
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    start = 0
    if resume:
        trainer = load_training_state(training_state_path(out), optimizer)
        start = int(trainer.get("step", 0))
        if "numpy_rng" in trainer:
            rng.bit_generator.state = trainer["numpy_rng"]
        log.info("resumed %s at step %d", out, start)
    history: list[dict[str, float]] = []
    for step in range(start, config.steps):
        for group in optimizer.param_groups:
            group["lr"] = config.lr * group["lr_mult"] * lr_factor(step, config)
        scene = scenes[int(rng.integers(len(scenes)))]
        positions = sample_clip(len(scene.frames), rng, config.clip_frames, config.clip_span)
        clip = clip_examples(scene, positions, dataroot, model.config, device)
        parts = train_step(model, optimizer, clip, loss_config, config.grad_clip)
        history.append(parts)
        if (step + 1) % config.log_every == 0 or step == start:
            log.info("step %d/%d %s: %s", step + 1, config.steps, scene.folder.name,
                     " ".join(f"{k}={v:.4f}" for k, v in sorted(parts.items())))
        if (step + 1) % config.save_every == 0 or step + 1 == config.steps:
            save_checkpoint(out, model, data_fingerprint=fingerprint, step=step + 1, optimizer=optimizer,
                            trainer_state={"step": step + 1, "numpy_rng": rng.bit_generator.state,
                                           "stage": config.stage},
                            extra={"stage": config.stage, "train_config": _train_config_json(config)})
    return history


def _train_config_json(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)


# ---- command line ---------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m histrackmap.model.train",
        description="Train HisTrackMap on extracted scenes (<extracted>/<scene>/frames.parquet + gt_instances.parquet) "
                    "with the camera images under --dataroot. Writes OUT (.safetensors weights), its JSON sidecar "
                    "and OUT's .train.safetensors (optimizer state, for --resume).")
    parser.add_argument("--extracted", required=True, type=Path, metavar="DIR",
                        help="folder of extracted scenes (python -m pipelines extract --out DIR)")
    parser.add_argument("--dataroot", required=True, type=Path, metavar="PATH",
                        help="dataset root the frames' image_path are relative to")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.safetensors", help="checkpoint to write")
    parser.add_argument("--config", choices=("tiny", "paper"), default="tiny",
                        help="model size (default: %(default)s; paper needs a GPU)")
    parser.add_argument("--roi", type=Roi.parse, default=Roi(), metavar="XxY",
                        help="region of interest the scenes were extracted with: 60x30 (default) or 100x50")
    parser.add_argument("--stage", type=int, choices=(1, 2, 3), default=3,
                        help="1: BEV pre-training, 2: decoder warm-up, 3: joint fine-tuning (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=1000, help="clips to train on (default: %(default)s)")
    parser.add_argument("--lr", type=float, default=5e-4, help="AdamW learning rate (default: %(default)s)")
    parser.add_argument("--warmup-steps", type=int, default=500, help="linear warm-up steps (default: %(default)s)")
    parser.add_argument("--save-every", type=int, default=200, help="checkpoint period in steps (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    parser.add_argument("--init", type=Path, default=None, metavar="CKPT",
                        help="start from this checkpoint's weights (e.g. the previous stage)")
    parser.add_argument("--resume", action="store_true", help="continue the run saved at --out")
    parser.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    try:
        folders = find_scene_folders(args.extracted)
    except FileNotFoundError as error:
        log.error("%s", error)
        return 2
    scenes = [TrainingScene.load(folder) for folder in folders]
    if args.resume:
        model, _ = load_checkpoint(args.out, device=device)
    elif args.init is not None:
        model, _ = load_checkpoint(args.init, device=device)
    else:
        torch.manual_seed(args.seed)
        preset = ModelConfig.tiny if args.config == "tiny" else ModelConfig.paper
        model = HisTrackMap(preset(args.roi)).to(device)
    if model.config.roi != args.roi:
        log.error("the checkpoint's ROI %s differs from --roi %s", model.config.roi.name, args.roi.name)
        return 2
    config = TrainConfig(stage=args.stage, steps=args.steps, lr=args.lr, warmup_steps=args.warmup_steps,
                         save_every=args.save_every, seed=args.seed)
    log.info("training %s (%s) on %d scene(s), %d frames, stage %d, %d steps", args.out, model.config.name,
             len(scenes), sum(len(s.frames) for s in scenes), config.stage, config.steps)
    train(model, scenes, args.dataroot, config, args.out, fingerprint=data_fingerprint(folders),
          resume=args.resume, device=device)
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["Clip", "TrainConfig", "TrainingScene", "build_optimizer", "clip_loss", "data_fingerprint",
           "find_scene_folders", "main", "sample_clip", "train", "train_step"]
