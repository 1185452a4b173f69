"""`python -m pipelines build-global-maps`: its options and its run (the whole DAG, then the output
folder: `pipelines.outputs`). What predicts is chosen in `pipelines.cli.predictor`."""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Sequence
from pathlib import Path

from histrackmap.datasets.base import DATASETS
from histrackmap.types import Roi
from pipelines.cli.common import (DEFAULT_OUT, EXIT_CODES_HELP, TRACKER_CHOICES, HelpFormatter, UsageError, add_common,
                                  check_dataroot, check_out, executor_of, extract_config, finish, open_store,
                                  plan_force, refused_before_run, splits_help)
from pipelines.cli.predictor import predict_config

log = logging.getLogger("pipelines")


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    build = commands.add_parser(
        "build-global-maps", help="the whole DAG: extract, predict, track, merge, evaluate, report",
        description="Run the whole DAG (index, extract, gt_tracks, predict, merge, evaluate, render, report) and "
                    "write OUT/scene_report.parquet, OUT/summary.json, OUT/report.html (one page to browse the run, "
                    "no network), OUT/global_maps/<scene>.parquet and .png (with the GT beneath), and "
                    "OUT/run.json (the keys of every artifact used). With --dataset demo (the default) it first "
                    "makes the embedded synthetic nuScenes and AV2 datasets (cached) and runs the trained tiny "
                    "HisTrackMap networks that ship in the package on their val split (one per camera rig; the "
                    "report names each checkpoint's sha256). OUT is written beside itself and swapped in "
                    "whole at the end (a reader sees the previous run or this one, never a mix); the same inputs "
                    "give the same artifact keys and digests on any cache and scheduler.",
        epilog=EXIT_CODES_HELP, formatter_class=HelpFormatter)
    build.add_argument("--dataset", default="demo", choices=("demo",) + DATASETS,
                       help="demo (synthetic, default), nuscenes or av2")
    build.add_argument("--dataroot", type=Path, default=None, metavar="PATH",
                       help="dataset root (required for nuscenes / av2; not used by demo)")
    build.add_argument("--split", default="val", metavar="SPLIT",
                       help=f"split name (default: val; demo: train or val). {splits_help()}")
    build.add_argument("--scenes", nargs="+", default=[], metavar="ID", help="only these scene / log ids")
    build.add_argument("--predictor", choices=("replay", "simulate", "histrackmap"), default=None,
                       help="replay: --predictions FILE; histrackmap: the network (--checkpoint FILE, or on the demo "
                            "the shipped demo networks); simulate: a seeded perception simulator from the GT (for "
                            "testing the stages after it). Default: replay with --predictions, else histrackmap")
    build.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                       help="HisTrackMap checkpoint (safetensors + JSON sidecar)")
    build.add_argument("--device", default="cpu", metavar="DEVICE",
                       help="histrackmap: where each worker runs the network: cpu (default), cuda (the worker's GPU; "
                            "a scene fails on a worker without one) or auto (the worker's GPU where it has one). Each "
                            "worker loads the checkpoint once. Not part of the predictions' cache key")
    build.add_argument("--predict-resources", nargs="+", default=[], metavar="NAME=N",
                       help="Dask worker resources each predict task needs, e.g. GPU=1: with --scheduler ADDRESS, "
                            "predict runs only on workers started with `dask worker ADDRESS --resources GPU=1` "
                            "while the others extract, merge and evaluate (combine with --device cuda)")
    build.add_argument("--predictions", type=Path, default=None, metavar="FILE",
                       help="predictions to replay, every vector of the file (mAP ranks them all): MapTracker / "
                            "StreamMapNet submission_vector.json, MapTracker's pos_predictions.pkl (its own track "
                            "ids; needs --trust-pickle), MapTR / MapTRv2 nuscmap_results.json or av2map_results.json "
                            "(3-D points: z dropped; centerlines skipped and counted in the report), or a predictions "
                            "Parquet. A file without any frame of a scene fails that scene; frames it lacks are "
                            "counted (scene_report n_frames_missing). A GlobalMapNet saved global map (its "
                            "MapBuilder.save_map JSON) is scored as a city map against the GT of the scenes it "
                            "drove: OUT/city_maps/<dataset>-<location>/ and run.json")
    build.add_argument("--trust-pickle", action="store_true",
                       help="allow a pickled predictions file (runs code from it: only for files you trust)")
    build.add_argument("--tracker", choices=TRACKER_CHOICES, default=None,
                       help="how predictions without track ids get them (ids from the file always win where it "
                            "has any): maptracker = as MapTracker's prepare_pred_tracks.py derives them for its "
                            "C-mAP (rows with score > 0.4; the others stay untracked detections: mAP only); "
                            "history-map = our instance-level history-map tracker (rows at or above its thresholds). "
                            "Default: maptracker for replay, history-map for simulate; the histrackmap network "
                            "tracks by itself")
    build.add_argument("--noise-level", type=int, choices=(0, 1, 2, 3), default=1,
                       help="simulate: perception noise preset, 0 = the GT itself (default: %(default)s)")
    build.add_argument("--simulate-seed", type=int, default=0, help="simulate: random seed (default: %(default)s)")
    build.add_argument("--max-missed-frames", type=int, default=0, metavar="N",
                       help="--tracker history-map: a track may go unmatched for up to N consecutive frames and keep "
                            "its id (default: 0, the paper's rule: an unmatched track ends)")
    build.add_argument("--simulate-track-ids", action="store_true",
                       help="simulate: emit track ids (default: none, the history-map tracker assigns them)")
    build.add_argument("--seed", type=int, default=0, help="demo data seed (default: %(default)s)")
    build.add_argument("--out", type=Path, default=Path(DEFAULT_OUT), metavar="DIR",
                       help="output folder (default: %(default)s)")
    add_common(build)
    return build


def run(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from pipelines.dag import RunPlan, run_plan
    from pipelines.outputs import write_build_outputs
    from pipelines.stages.common import DatasetRef
    from pipelines.stages.city import city_stage_config
    from pipelines.stages.merge import MergeStageConfig
    from pipelines.stages.report import ReportConfig

    from pipelines.cli import saved_map

    if args.predictions is not None and saved_map.is_globalmapnet_map(args.predictions):
        if args.predictor not in (None, "replay"):
            raise UsageError(f"--predictions {args.predictions} is a GlobalMapNet saved map: it is replayed as it is "
                             f"(no --predictor {args.predictor})")
        return saved_map.run(args, argv)  # the saved map scored as a city map (no predict / merge / fold)
    with refused_before_run():  # bad options and inputs fail before any work
        if args.dataset == "demo" and args.dataroot is not None:
            raise UsageError("--dataroot is not used with --dataset demo (the demo data lives in the cache)")
        choice = predict_config(args, ("av2", "nuscenes") if args.dataset == "demo" else (args.dataset,))
        resources = _predict_resources(args)
        dataroot = None if args.dataset == "demo" else check_dataroot(args.dataset, args.dataroot, args.split)
        check_out(args.out)
    store = open_store(args.cache)
    prior = {}
    demo = None
    if dataroot is None:
        from pipelines.stages.demo_data import demo_datasets, run_demo_data, splits_for

        demo = run_demo_data(store, args.seed, force="demo_data" in args.force, splits=splits_for(args.split))
        log.info("demo data (seed %d) %s: %s", args.seed, "generated" if demo.executed else "cached", demo.path)
        prior["demo_data"] = demo
    with refused_before_run():
        datasets = (tuple(demo_datasets(demo, args.split)) if demo is not None
                    else (DatasetRef(args.dataset, str(dataroot), args.split),))
        plan = RunPlan(datasets=datasets, extract=extract_config(args.roi, args.split), predict=choice.config,
                       predict_by_dataset=choice.by_dataset, merge=MergeStageConfig(),
                       evaluate=_evaluate_config(args.roi),
                       report=ReportConfig(predictor=choice.label, splits=tuple((d.dataset, d.split) for d in datasets),
                                           note=choice.note, models=choice.models),
                       scenes=tuple(args.scenes), force=plan_force(args.force), predict_resources=resources,
                       city=city_stage_config(args.roi))
    with executor_of(args) as executor:
        log.info("build-global-maps %s on %s (predictor %s), cache %s",
                 ", ".join(f"{d.dataset}/{d.split}" for d in datasets), executor.description, choice.label, store.root)
        result = run_plan(plan, store, executor, progress=not args.no_progress, prior=prior)
    run_json = write_build_outputs(result, args.out, command="build-global-maps", argv=argv,
                                   extra={"cache": str(store.root), "scheduler": executor.description,
                                          "predictor": choice.label})
    return finish(result, run_json)


def _predict_resources(args: argparse.Namespace) -> tuple[tuple[str, float], ...]:
    """--predict-resources NAME=N ... as (name, amount) pairs; only on a Dask cluster."""
    resources = []
    for item in args.predict_resources:
        name, _, amount = item.partition("=")
        try:
            value = float(amount)
        except ValueError:
            value = -1.0
        if not name or value <= 0:
            raise UsageError(f"--predict-resources {item!r}: expected NAME=N with N > 0, e.g. GPU=1")
        resources.append((name, value))
    from pipelines.executor import SCHEDULER_ENV

    if resources and (args.scheduler or os.environ.get(SCHEDULER_ENV, "")) in ("", "sync", "local"):
        raise UsageError("--predict-resources places predict tasks on the workers of a Dask cluster that offer them: "
                         "give --scheduler tcp://host:8786 (workers started with `dask worker ADDRESS --resources "
                         "GPU=1`)")
    return tuple(resources)


def _evaluate_config(roi: Roi):  # noqa: ANN202 - EvaluateConfig
    from histrackmap.metrics import MetricsConfig
    from pipelines.stages.evaluate import EvaluateConfig

    return EvaluateConfig(metrics=MetricsConfig(roi=roi, cmap_derive_track_ids="never"))


