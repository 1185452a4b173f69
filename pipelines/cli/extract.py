"""`python -m pipelines extract`: its options and its run (the DAG up to `gt_tracks`, then OUT/<scene>/)."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from histrackmap.datasets.base import DATASETS
from pipelines.cli.common import (EXIT_CODES_HELP, HelpFormatter, add_common, check_dataroot, check_out, executor_of,
                                  extract_config, finish, open_store, refused_before_run, splits_help)

log = logging.getLogger("pipelines")


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    extract = commands.add_parser(
        "extract", help="extract frames and GT instances (with GT track ids) per scene to Parquet",
        description="Extract each scene's keyframes (frames.parquet) and vector-map ground truth "
                    "(gt_instances.parquet, gt_track_id filled) into OUT/<scene_id>/, by MapTracker's "
                    "conventions (docs/data.md). Also writes OUT/run.json with every artifact key. OUT is "
                    "written beside itself and swapped in whole at the end.",
        epilog=EXIT_CODES_HELP, formatter_class=HelpFormatter)
    extract.add_argument("--dataset", required=True, choices=DATASETS, help="dataset format")
    extract.add_argument("--dataroot", required=True, type=Path, metavar="PATH",
                         help="nuScenes: folder with v1.0-*/, maps/, samples/; AV2: folder containing "
                              "sensor/<split>/<log_id>/")
    extract.add_argument("--split", default="val", metavar="SPLIT", help=f"split name (default: val). {splits_help()}")
    extract.add_argument("--scenes", nargs="+", default=[], metavar="ID", help="only these scene / log ids")
    extract.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    extract.add_argument("--no-track-ids", action="store_true",
                         help="skip the gt_tracks stage (gt_track_id stays null)")
    add_common(extract)
    return extract


def run(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from pipelines.dag import RunPlan, run_plan
    from pipelines.outputs import write_extract_outputs
    from pipelines.stages.common import DatasetRef

    with refused_before_run():
        dataroot = check_dataroot(args.dataset, args.dataroot, args.split)
        check_out(args.out)
        plan = RunPlan(datasets=(DatasetRef(args.dataset, str(dataroot), args.split),),
                       extract=extract_config(args.roi, args.split), track_gt=not args.no_track_ids,
                       scenes=tuple(args.scenes), force=frozenset(args.force))
    store = open_store(args.cache)
    with executor_of(args) as executor:
        log.info("extract %s/%s from %s on %s, cache %s", args.dataset, args.split, dataroot, executor.description,
                 store.root)
        result = run_plan(plan, store, executor, progress=not args.no_progress)
    run_json = write_extract_outputs(result, args.out, command="extract", argv=argv,
                                     extra={"cache": str(store.root), "scheduler": executor.description})
    return finish(result, run_json)


