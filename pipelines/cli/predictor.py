"""What predicts in build-global-maps: the predictor of the options (replay, simulate, the network: one
checkpoint per camera rig on the demo), the report's label, summary.json's note and models."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipelines.cli.common import UsageError


@dataclass(frozen=True)
class PredictChoice:
    """What predicts: the default config, per-dataset overrides (the demo's one network per camera
    rig), the report's predictor label, a note for summary.json, and the network checkpoints' digests."""

    config: Any  # PredictConfig
    by_dataset: tuple[tuple[str, Any], ...] = ()
    label: str = ""
    note: str = ""
    models: tuple[tuple[str, str], ...] = ()


def predict_config(args: argparse.Namespace, datasets: Sequence[str]) -> PredictChoice:
    from pipelines.stages.predict import FileRef, PredictConfig

    predictor = args.predictor
    if predictor is None:
        if args.predictions is not None:
            predictor = "replay"
        elif args.checkpoint is not None or args.dataset == "demo":
            predictor = "histrackmap"
        else:
            raise UsageError("choose a predictor: --predictions FILE (replay), --checkpoint FILE (histrackmap) or "
                             "--predictor simulate (a perception simulator built from the GT, for testing)")
    if predictor == "replay" and args.predictions is None:
        raise UsageError("--predictor replay needs --predictions FILE")
    if predictor == "histrackmap" and args.checkpoint is None and args.dataset != "demo":
        raise UsageError("--predictor histrackmap needs --checkpoint FILE")
    if predictor == "histrackmap" and args.tracker is not None:
        raise UsageError("--tracker applies to replay and simulate: the histrackmap network tracks by itself")
    if predictor != "histrackmap" and args.device != "cpu":
        raise UsageError(f"--device applies to the histrackmap network, not to --predictor {predictor}")
    simulate = None
    if predictor == "simulate":
        from histrackmap.predictors.simulate import noise_level

        simulate = noise_level(args.noise_level, seed=args.simulate_seed, emit_track_ids=args.simulate_track_ids,
                               roi=args.roi)
    from histrackmap.geometry.raster import BevGrid
    from histrackmap.tracking import TrackerConfig

    checkpoints: dict[str, Any] = {}
    if predictor == "histrackmap":
        if args.checkpoint is not None:
            checkpoints = {name: FileRef.of_checkpoint(args.checkpoint) for name in datasets}
        else:
            checkpoints = {name: FileRef.of_checkpoint(shipped_checkpoint(name)) for name in datasets}
    config = PredictConfig(
        predictor=predictor, simulate=simulate,
        tracker=TrackerConfig(grid=BevGrid.for_roi(args.roi), max_missed_frames=args.max_missed_frames),
        track_ids=args.tracker,
        predictions=FileRef.of(args.predictions) if predictor == "replay" else None,
        trust_pickle=bool(args.trust_pickle),
        checkpoint=next(iter(checkpoints.values()), None),
        roi=args.roi,
        device=args.device,
    )
    by_dataset = tuple((name, dataclasses.replace(config, checkpoint=ref)) for name, ref in checkpoints.items())
    note = ""
    if predictor == "histrackmap" and args.checkpoint is None:
        note = ("the demo runs the trained tiny HisTrackMap networks that ship in the package "
                "(histrackmap/model/weights/demo-<dataset>.safetensors, made by `make train-demo`)")
    return PredictChoice(config=config, by_dataset=by_dataset, label=predictor, note=note,
                         models=tuple((name, ref.sha256) for name, ref in checkpoints.items()))


def shipped_checkpoint(dataset: str) -> Path:
    from histrackmap.model.shipped import demo_checkpoint

    try:
        return demo_checkpoint(dataset)
    except FileNotFoundError as error:
        raise UsageError(f"{error}; or choose --predictor simulate") from None


