"""Command line: `python -m pipelines {extract,build-global-maps,demo-data} --help`."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from histrackmap.datasets.base import DATASETS, SPLITS, DatasetError, ExtractConfig
from histrackmap.types import Roi

DEFAULT_CACHE = os.environ.get("HISTRACKMAP_CACHE", ".cache/histrackmap")
DEFAULT_OUT = "out/global-maps"
DEFAULT_TIMEOUT_S = 300.0
STAGE_NAMES = ("demo_data", "index", "extract", "gt_tracks", "predict", "merge", "evaluate", "render", "report",
               "train")
TRACKER_CHOICES = ("maptracker", "history-map")  # histrackmap.predictors.track_ids.TRACKERS
EXIT_OK = 0
EXIT_FAILED_SCENES = 1
EXIT_USAGE = 2
EXIT_OUTPUT = 3
EXIT_NO_WORKERS = 4
EXIT_INTERRUPTED = 130
EXIT_CODES_HELP = """exit status:
  0    every scene and the report done, outputs written
  1    a scene (or the report) failed: its error is in run.json and the report; every good
       artifact is kept and the output folder is written
  2    bad arguments or input that stops the run before it starts (unknown split, missing
       dataroot, unknown scene id, unreachable scheduler, an --out that is not an output folder)
  3    could not write the outputs (the output folder or the cache: read-only, full, no
       permission); the output folder keeps the previous run's files
  4    no Dask worker was connected for --timeout seconds; the artifacts finished so far stay in
       the cache and the output folder keeps the previous run's files
  130  interrupted (Ctrl-C); as 4"""

log = logging.getLogger("pipelines")


class UsageError(ValueError):
    """Bad command line input (exit status 2)."""


class _HelpFormatter(argparse.HelpFormatter):
    """argparse's wrapping, but the exit status table keeps its lines."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith("exit status:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def _splits_help() -> str:
    return "; ".join(f"{name}: {', '.join(splits)}" for name, splits in SPLITS.items())


def _add_common(parser: argparse.ArgumentParser, *, roi: bool = True) -> None:
    parser.add_argument("--cache", type=Path, default=Path(DEFAULT_CACHE), metavar="DIR",
                        help="artifact store (content-addressed; shared by runs; default: %(default)s, "
                             "or $HISTRACKMAP_CACHE)")
    parser.add_argument("--scheduler", default=None, metavar="WHERE",
                        help="'sync' (in-process, for debugging), 'local' (a LocalCluster sized to this machine) "
                             "or a Dask scheduler address like tcp://host:8786 (cache and dataroot must then be "
                             "paths every worker sees). Default: $DASK_SCHEDULER_ADDRESS if set, else local")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes of the LocalCluster (default: one per core)")
    parser.add_argument("--timeout", type=_timeout, default=DEFAULT_TIMEOUT_S, metavar="SECONDS",
                        help="distributed runs: fail (exit 4) when no Dask worker has been connected for SECONDS, "
                             "keeping every finished artifact; 0 waits forever (default: %(default)g)")
    parser.add_argument("--force", nargs="+", action="extend", default=[], choices=STAGE_NAMES, metavar="STAGE",
                        help=f"recompute STAGE and every stage downstream of it ({', '.join(STAGE_NAMES)})")
    if roi:
        parser.add_argument("--roi", type=_roi, default=Roi(), metavar="XxY",
                            help="region of interest in metres, x (forward) extent x y (left) extent: 60x30 "
                                 "(default) or 100x50")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging (tracebacks of failed scenes)")


def _timeout(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds >= 0, got {text!r}")
    return value


def _roi(text: str) -> Roi:
    try:
        return Roi.parse(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pipelines",
        description="histrackmap pipelines: extract vector-map GT, track, merge into global maps, score. "
                    "Every stage's output is an artifact in a content-addressed cache; a second run recomputes "
                    "nothing that did not change.", epilog=EXIT_CODES_HELP,
        formatter_class=_HelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    extract = commands.add_parser(
        "extract", help="extract frames and GT instances (with GT track ids) per scene to Parquet",
        description="Extract each scene's keyframes (frames.parquet) and vector-map ground truth "
                    "(gt_instances.parquet, gt_track_id filled) into OUT/<scene_id>/, by MapTracker's "
                    "conventions (data.md). Also writes OUT/run.json with every artifact key. OUT is "
                    "written beside itself and swapped in whole at the end.",
        epilog=EXIT_CODES_HELP, formatter_class=_HelpFormatter)
    extract.add_argument("--dataset", required=True, choices=DATASETS, help="dataset format")
    extract.add_argument("--dataroot", required=True, type=Path, metavar="PATH",
                         help="nuScenes: folder with v1.0-*/, maps/, samples/; AV2: folder containing "
                              "sensor/<split>/<log_id>/")
    extract.add_argument("--split", default="val", metavar="SPLIT", help=f"split name (default: val). {_splits_help()}")
    extract.add_argument("--scenes", nargs="+", default=[], metavar="ID", help="only these scene / log ids")
    extract.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    extract.add_argument("--no-track-ids", action="store_true",
                         help="skip the gt_tracks stage (gt_track_id stays null)")
    _add_common(extract)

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
        epilog=EXIT_CODES_HELP, formatter_class=_HelpFormatter)
    build.add_argument("--dataset", default="demo", choices=("demo",) + DATASETS,
                       help="demo (synthetic, default), nuscenes or av2")
    build.add_argument("--dataroot", type=Path, default=None, metavar="PATH",
                       help="dataset root (required for nuscenes / av2; not used by demo)")
    build.add_argument("--split", default="val", metavar="SPLIT",
                       help=f"split name (default: val; demo: train or val). {_splits_help()}")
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
                            "counted (scene_report n_frames_missing)")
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
    _add_common(build)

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
    trainer.add_argument("--threads", type=int, default=2, help="torch CPU threads (default: %(default)s)")
    trainer.add_argument("--out", type=Path, default=None, metavar="DIR",
                         help="copy <dataset>.safetensors (+ .json sidecar, .learning.json) here")
    trainer.add_argument("--ship", action="store_true",
                         help="write the checkpoints into the package as the shipped demo networks")
    _add_common(trainer)

    demo = commands.add_parser(
        "demo-data", help="write the embedded synthetic nuScenes and AV2 datasets into the cache",
        description="Generate the demo datasets (a seeded synthetic world written as real nuScenes and AV2 "
                    "datasets) into the artifact cache, once per seed and generator version, and print their roots.")
    demo.add_argument("--cache", type=Path, default=Path(DEFAULT_CACHE), metavar="DIR",
                      help="artifact store (default: %(default)s)")
    demo.add_argument("--seed", type=int, default=0, help="world seed (default: %(default)s)")
    demo.add_argument("--force", action="store_true", help="regenerate even if cached")
    demo.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


@contextlib.contextmanager
def cli_logging(verbose: bool) -> Iterator[None]:
    """Log lines through tqdm.write (so they do not tear the progress bar); restored on exit."""
    from tqdm import tqdm

    class TqdmHandler(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            try:
                tqdm.write(self.format(record), file=sys.stderr)
            except Exception:  # logging must never break the run
                self.handleError(record)

    handler = TqdmHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-5s %(message)s", datefmt="%H:%M:%S"))
    ours = [logging.getLogger(name) for name in ("pipelines", "histrackmap")]
    saved = [(lg, lg.level) for lg in ours]
    root = logging.getLogger()
    root.addHandler(handler)
    for lg in ours:
        lg.setLevel(logging.DEBUG if verbose else logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        for lg, level in saved:
            lg.setLevel(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Run a command; returns the exit status (see EXIT_CODES_HELP)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from pipelines.cache import ArtifactError
    from pipelines.executor import NoWorkersError, SchedulerError
    from pipelines.outputs import OutputError
    from pipelines.stages.common import describe_error

    with cli_logging(args.verbose):
        try:
            if args.command == "extract":
                return cmd_extract(args, argv)
            if args.command == "build-global-maps":
                return cmd_build(args, argv)
            if args.command == "train":
                return cmd_train(args)
            return cmd_demo_data(args)
        except (UsageError, DatasetError, SchedulerError, FileNotFoundError, ValueError) as error:
            log.error("%s", error)
            return EXIT_USAGE
        except (NoWorkersError, TimeoutError) as error:  # TimeoutError: the cluster stopped answering
            log.error("%s", describe_error(error) if isinstance(error, TimeoutError) else error)
            return EXIT_NO_WORKERS
        except (OutputError, ArtifactError, OSError) as error:
            log.error("could not write the outputs: %s", error)
            return EXIT_OUTPUT
        except KeyboardInterrupt:
            log.error("interrupted: the artifacts finished so far stay in the cache; the output folder is unchanged")
            return EXIT_INTERRUPTED


def _check_dataroot(dataset: str, dataroot: Path | None, split: str) -> Path:
    from histrackmap.datasets.base import check_dataset_and_split

    check_dataset_and_split(dataset, split)
    if dataroot is None:
        raise UsageError(f"--dataroot is required for --dataset {dataset}")
    dataroot = dataroot.expanduser().absolute()
    if not dataroot.is_dir():
        raise UsageError(f"--dataroot {dataroot}: no such folder")
    return dataroot


def _extract_config(roi: Roi, split: str) -> ExtractConfig:
    return ExtractConfig(roi=roi, oldsplit_frames=(split == "oldsplit_val"))


def _check_out(out: Path) -> None:
    """Before any work: an --out this run may replace, with a writable folder beside it."""
    from pipelines.outputs import OutputRefused, check_out_folder

    try:
        check_out_folder(out)  # OutputError (exit 3) when nothing can be written beside it
    except OutputRefused as error:
        raise UsageError(str(error)) from None


def _store(cache: Path):  # noqa: ANN202 - ArtifactStore
    from pipelines.cache import ArtifactStore
    from pipelines.dag import new_run_id

    return ArtifactStore(cache, run_id=new_run_id())


def _executor(args: argparse.Namespace):  # noqa: ANN202 (an open_executor context manager)
    """The executor of `--scheduler`, `--workers` and `--timeout` (0: wait for workers forever)."""
    from pipelines.executor import open_executor

    return open_executor(args.scheduler, workers=args.workers,
                         no_worker_timeout_s=args.timeout if args.timeout > 0 else None)


def cmd_extract(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from pipelines.dag import RunPlan, run_plan
    from pipelines.outputs import write_extract_outputs
    from pipelines.stages.common import DatasetRef

    dataroot = _check_dataroot(args.dataset, args.dataroot, args.split)
    _check_out(args.out)
    plan = RunPlan(datasets=(DatasetRef(args.dataset, str(dataroot), args.split),),
                   extract=_extract_config(args.roi, args.split), track_gt=not args.no_track_ids,
                   scenes=tuple(args.scenes), force=frozenset(args.force))
    store = _store(args.cache)
    with _executor(args) as executor:
        log.info("extract %s/%s from %s on %s, cache %s", args.dataset, args.split, dataroot, executor.description,
                 store.root)
        result = run_plan(plan, store, executor, progress=not args.no_progress)
    run_json = write_extract_outputs(result, args.out, command="extract", argv=argv,
                                     extra={"cache": str(store.root), "scheduler": executor.description})
    return _finish(result, run_json)


def cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from pipelines.cache import ArtifactStore
    from pipelines.dag import RunPlan
    from pipelines.stages.common import DatasetRef
    from pipelines.training import DEMO_SCHEDULES, copy_checkpoint, demo_train_config, train_datasets

    store = ArtifactStore(args.cache)
    if args.dataset == "demo":
        from pipelines.stages.demo_data import demo_datasets, run_demo_data

        demo = run_demo_data(store, 0, force="demo_data" in args.force)
        train_sets = demo_datasets(demo, args.split)
        held_out = {d.dataset: d for d in demo_datasets(demo, args.val_split)} if args.val_split != "none" else {}
    else:
        dataroot = _check_dataroot(args.dataset, args.dataroot, args.split)
        train_sets = [DatasetRef(args.dataset, str(dataroot), args.split)]
        held_out = {}
        if args.val_split != "none":
            _check_dataroot(args.dataset, dataroot, args.val_split)
            held_out[args.dataset] = DatasetRef(args.dataset, str(dataroot), args.val_split)
    overrides = {name: getattr(args, name) for name in ("stage1_steps", "stage2_steps", "stage3_steps",
                                                        "clips_per_step") if getattr(args, name) is not None}
    configs = {d.dataset: demo_train_config(d.dataset, dataclasses.replace(DEMO_SCHEDULES[d.dataset], **overrides),
                                            seed=args.seed, threads=args.threads) for d in train_sets}
    plan = RunPlan(datasets=tuple(train_sets), extract=_extract_config(args.roi, args.split),
                   force=_plan_force([s for s in args.force if s not in ("train", "demo_data")]))
    with _executor(args) as executor:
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


def cmd_demo_data(args: argparse.Namespace) -> int:
    from pipelines.cache import ArtifactStore
    from pipelines.stages.demo_data import run_demo_data

    ref = run_demo_data(ArtifactStore(args.cache), args.seed, force=args.force)
    log.info("demo data (seed %d) %s: %s", args.seed, "generated" if ref.executed else "cached", ref.path)
    for name, relative in sorted(ref.meta["roots"].items()):
        sys.stdout.write(f"{name}\t{Path(ref.path) / relative}\t{', '.join(ref.meta['splits'].get(name, []))}\n")
    return 0


def cmd_build(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from pipelines.dag import RunPlan, run_plan
    from pipelines.outputs import write_build_outputs
    from pipelines.stages.common import DatasetRef
    from pipelines.stages.merge import MergeStageConfig
    from pipelines.stages.city import city_stage_config
    from pipelines.stages.report import ReportConfig

    if args.dataset == "demo" and args.dataroot is not None:
        raise UsageError("--dataroot is not used with --dataset demo (the demo data lives in the cache)")
    choice = _predict_config(args, ("av2", "nuscenes") if args.dataset == "demo" else (args.dataset,))
    label = choice.label  # bad predictor options fail before any work
    resources = _predict_resources(args)
    _check_out(args.out)
    store = _store(args.cache)
    prior = {}
    if args.dataset == "demo":
        from pipelines.stages.demo_data import demo_datasets, run_demo_data

        demo = run_demo_data(store, args.seed, force="demo_data" in args.force)
        log.info("demo data (seed %d) %s: %s", args.seed, "generated" if demo.executed else "cached", demo.path)
        prior["demo_data"] = demo
        datasets = tuple(demo_datasets(demo, args.split))
    else:
        dataroot = _check_dataroot(args.dataset, args.dataroot, args.split)
        datasets = (DatasetRef(args.dataset, str(dataroot), args.split),)
    plan = RunPlan(datasets=datasets, extract=_extract_config(args.roi, args.split), predict=choice.config,
                   predict_by_dataset=choice.by_dataset, merge=MergeStageConfig(), evaluate=_evaluate_config(args.roi),
                   report=ReportConfig(predictor=label, splits=tuple((d.dataset, d.split) for d in datasets),
                                       note=choice.note, models=choice.models),
                   scenes=tuple(args.scenes), force=_plan_force(args.force), predict_resources=resources,
                   city=city_stage_config(args.roi))
    with _executor(args) as executor:
        log.info("build-global-maps %s on %s (predictor %s), cache %s",
                 ", ".join(f"{d.dataset}/{d.split}" for d in datasets), executor.description, label, store.root)
        result = run_plan(plan, store, executor, progress=not args.no_progress, prior=prior)
    run_json = write_build_outputs(result, args.out, command="build-global-maps", argv=argv,
                                   extra={"cache": str(store.root), "scheduler": executor.description,
                                          "predictor": label})
    return _finish(result, run_json)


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


def _plan_force(stages: list[str]) -> frozenset[str]:
    """--force demo_data regenerates the demo data (before the plan) and recomputes every stage of it."""
    forced = set(stages)
    if "demo_data" in forced:
        forced = (forced - {"demo_data"}) | {"index"}
    return frozenset(forced)


@dataclass(frozen=True)
class PredictChoice:
    """What predicts: the default config, per-dataset overrides (the demo's one network per camera
    rig), the report's predictor label, a note for summary.json, and the network checkpoints' digests."""

    config: Any  # PredictConfig
    by_dataset: tuple[tuple[str, Any], ...] = ()
    label: str = ""
    note: str = ""
    models: tuple[tuple[str, str], ...] = ()


def _predict_config(args: argparse.Namespace, datasets: Sequence[str]) -> PredictChoice:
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
            checkpoints = {name: FileRef.of_checkpoint(_shipped_checkpoint(name)) for name in datasets}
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


def _shipped_checkpoint(dataset: str) -> Path:
    from histrackmap.model.shipped import demo_checkpoint

    try:
        return demo_checkpoint(dataset)
    except FileNotFoundError as error:
        raise UsageError(f"{error}; or choose --predictor simulate") from None


def _evaluate_config(roi: Roi):  # noqa: ANN202 - EvaluateConfig
    from histrackmap.metrics import MetricsConfig
    from pipelines.stages.evaluate import EvaluateConfig

    return EvaluateConfig(metrics=MetricsConfig(roi=roi, cmap_derive_track_ids="never"))


def _finish(result, run_json: Path) -> int:  # noqa: ANN001 - RunResult
    ok = len(result.scenes) - len({(f.scene_id) for f in result.failures if f.scene_id != "*"})
    log.info("%d scene(s) done, %d failed; %d stage(s) executed (%s) in %.1f s; %s", ok,
             len(result.scenes) - ok, result.executed,
             ", ".join(f"{k} {v}" for k, v in result.executed_by_stage.items()) or "all cached", result.wall_s, run_json)
    for failure in result.failures:
        log.error("failed: scene %s, stage %s: %s", failure.scene_id, failure.stage, failure.message)
    return EXIT_FAILED_SCENES if result.failures else EXIT_OK
