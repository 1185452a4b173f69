"""`python -m pipelines train`: its options and its run (`pipelines.training`: extract, then one cached
`train` stage per dataset; `--ship` copies the networks into the package)."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from histrackmap.datasets.base import DATASETS
from pipelines.cli.common import add_common, check_dataroot, executor_of, extract_config, plan_force, refused_before_run

log = logging.getLogger("pipelines")


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    trainer = commands.add_parser(
        "train", help="train the HisTrackMap network on a split (a cached, content-addressed train stage)",
        description="Extract the training split (and the held-out split) as the DAG does, then train the network "
                    "per dataset in one `train` stage whose key covers the scenes' artifacts, the model and training "
                    "config, the code and the seed: a rerun with nothing changed trains nothing. With --dataset demo "
                    "(default) it trains one tiny network per camera rig (nuScenes, AV2) on the demo's train split "
                    "and validates on its val split; --ship writes them into the package "
                    "(histrackmap/model/weights/demo-<dataset>.safetensors), where build-global-maps finds them.")
    trainer.add_argument("--dataset", default="demo", choices=("demo",) + DATASETS,
                         help="demo (synthetic, default), nuscenes or av2")
    trainer.add_argument("--dataroot", type=Path, default=None, metavar="PATH", help="dataset root (nuscenes / av2)")
    trainer.add_argument("--split", default="train", metavar="SPLIT", help="training split (default: %(default)s)")
    trainer.add_argument("--val-split", default="val", metavar="SPLIT",
                         help="held-out split scored during training ('none': no validation; default: %(default)s)")
    trainer.add_argument("--stage1-steps", type=int, default=None, metavar="N",
                         help="BEV pre-training steps (default: the demo schedule's)")
    trainer.add_argument("--stage2-steps", type=int, default=None, metavar="N", help="decoder warm-up steps")
    trainer.add_argument("--stage3-steps", type=int, default=None, metavar="N", help="joint fine-tuning steps")
    trainer.add_argument("--clips-per-step", type=int, default=None, metavar="N", help="clips averaged per step")
    trainer.add_argument("--seed", type=int, default=0, help="initial weights and clip sampling (default: %(default)s)")
    trainer.add_argument("--threads", type=int, default=1,
                         help="torch CPU threads per training process (default: %(default)s: the datasets' networks "
                              "train side by side, as many at once as the cores hold their threads)")
    trainer.add_argument("--out", type=Path, default=None, metavar="DIR",
                         help="copy <dataset>.safetensors (+ .json sidecar, .learning.json) here")
    trainer.add_argument("--ship", action="store_true",
                         help="write the checkpoints into the package as the shipped demo networks")
    add_common(trainer)
    return trainer


def run(args: argparse.Namespace, argv: Sequence[str]) -> int:  # noqa: ARG001 - as every command
    import dataclasses

    from pipelines.cache import ArtifactStore
    from pipelines.dag import RunPlan
    from pipelines.stages.common import DatasetRef
    from pipelines.training import DEMO_SCHEDULES, copy_checkpoint, demo_train_config, train_datasets

    store = ArtifactStore(args.cache)
    demo = None
    if args.dataset == "demo":
        from pipelines.stages.demo_data import demo_datasets, run_demo_data

        demo = run_demo_data(store, 0, force="demo_data" in args.force)
    with refused_before_run():
        if demo is not None:
            train_sets = demo_datasets(demo, args.split)
            held_out = {d.dataset: d for d in demo_datasets(demo, args.val_split)} if args.val_split != "none" else {}
        else:
            dataroot = check_dataroot(args.dataset, args.dataroot, args.split)
            train_sets = [DatasetRef(args.dataset, str(dataroot), args.split)]
            held_out = {}
            if args.val_split != "none":
                check_dataroot(args.dataset, dataroot, args.val_split)
                held_out[args.dataset] = DatasetRef(args.dataset, str(dataroot), args.val_split)
        overrides = {name: getattr(args, name) for name in ("stage1_steps", "stage2_steps", "stage3_steps",
                                                            "clips_per_step") if getattr(args, name) is not None}
        configs = {d.dataset: demo_train_config(d.dataset, dataclasses.replace(DEMO_SCHEDULES[d.dataset], **overrides),
                                                seed=args.seed, threads=args.threads) for d in train_sets}
        plan = RunPlan(datasets=tuple(train_sets), extract=extract_config(args.roi, args.split),
                       force=plan_force([s for s in args.force if s not in ("train", "demo_data")]))
    with executor_of(args) as executor:
        trained = train_datasets(store, executor, train_sets, held_out, configs, plan=plan,
                                 force="train" in args.force, progress=not args.no_progress)
    for dataset, ref in trained.items():
        targets = []
        if args.out is not None:
            targets.append(Path(args.out) / f"{dataset}.safetensors")
        if args.ship:
            from histrackmap.model.shipped import WEIGHTS_FOLDER, demo_checkpoint_name

            targets.append(WEIGHTS_FOLDER / demo_checkpoint_name(dataset))
        for target in targets:
            log.info("train %s: wrote %s", dataset, copy_checkpoint(ref, target))
        log.info("train %s: validation %s", dataset, ref.meta.get("validation"))
    return 0


