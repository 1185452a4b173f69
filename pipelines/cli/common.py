"""What every command shares: exit codes, the common options, logging, the dataroot / --out checks,
the store and executor of the options, and the end-of-run summary."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

from histrackmap.datasets.base import SPLITS, DatasetError, ExtractConfig
from histrackmap.types import ROI_60X30, Roi

DEFAULT_CACHE = os.environ.get("HISTRACKMAP_CACHE", ".cache/histrackmap")
DEFAULT_OUT = "out/global-maps"
DEFAULT_TIMEOUT_S = 300.0
TRACKER_CHOICES = ("maptracker", "history-map")  # histrackmap.metrics.track_ids.TRACKERS
EXIT_OK = 0
EXIT_FAILED_SCENES = 1
EXIT_USAGE = 2
EXIT_OUTPUT = 3
EXIT_NO_WORKERS = 4
EXIT_INTERRUPTED = 130
EXIT_CODES_HELP = """exit status:
  0    every scene and the report done, outputs written
  1    a scene (or the report) failed: its error is in run.json and the report; every good
       artifact is kept and the output folder is written. Also a run that fails after it
       started (train: a split that did not extract cleanly)
  2    bad arguments or input that stops the run before it starts (unknown split, missing
       dataroot, unknown scene id, unreachable scheduler, an --out that is not an output folder)
  3    could not write the outputs or read back the cache (the output folder or the cache:
       read-only, full, no permission, a file gone mid-run); the output folder keeps the
       previous run's files
  4    no Dask worker was connected for --timeout seconds; the artifacts finished so far stay in
       the cache and the output folder keeps the previous run's files
  130  interrupted (Ctrl-C); as 4"""

log = logging.getLogger("pipelines")


class StageNames(Sequence[str]):
    """The stage registry's names (pipelines.registry), read when argparse first looks (a `--force`
    given, or --help): the registry imports every stage, which a command without --force need not."""

    def _names(self) -> tuple[str, ...]:
        from pipelines.registry import names

        return names()

    def __getitem__(self, index):  # noqa: ANN001, ANN204 - Sequence's
        return self._names()[index]

    def __len__(self) -> int:
        return len(self._names())


class UsageError(ValueError):
    """Bad command line input, or input refused before the run starts (exit status 2)."""


@contextlib.contextmanager
def refused_before_run() -> Iterator[None]:
    """The checks a command makes before any work: their ValueError / DatasetError / a missing file
    become a `UsageError` (exit 2); the same errors raised later mean the run failed (1 or 3)."""
    try:
        yield
    except UsageError:
        raise
    except (ValueError, DatasetError, FileNotFoundError) as error:
        raise UsageError(str(error)) from error


class HelpFormatter(argparse.HelpFormatter):
    """argparse's wrapping, but the exit status table keeps its lines."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith("exit status:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def splits_help() -> str:
    return "; ".join(f"{name}: {', '.join(splits)}" for name, splits in SPLITS.items())


def add_common(parser: argparse.ArgumentParser, *, roi: bool = True) -> None:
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
    parser.add_argument("--force", nargs="+", action="extend", default=[], choices=StageNames(), metavar="STAGE",
                        help="recompute STAGE and every stage downstream of it (%(choices)s; README, \"Stages\")")
    if roi:
        parser.add_argument("--roi", type=_roi, default=ROI_60X30, metavar="XxY",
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


def check_dataroot(dataset: str, dataroot: Path | None, split: str) -> Path:
    from histrackmap.datasets.base import check_dataset_and_split

    check_dataset_and_split(dataset, split)
    if dataroot is None:
        raise UsageError(f"--dataroot is required for --dataset {dataset}")
    dataroot = dataroot.expanduser().absolute()
    if not dataroot.is_dir():
        raise UsageError(f"--dataroot {dataroot}: no such folder")
    return dataroot


def extract_config(roi: Roi, split: str) -> ExtractConfig:
    return ExtractConfig(roi=roi, oldsplit_frames=(split == "oldsplit_val"))


def check_out(out: Path) -> None:
    """Before any work: an --out this run may replace, with a writable folder beside it."""
    from pipelines.outputs import OutputRefused, check_out_folder

    try:
        check_out_folder(out)  # OutputError (exit 3) when nothing can be written beside it
    except OutputRefused as error:
        raise UsageError(str(error)) from None


def open_store(cache: Path):  # noqa: ANN202 - ArtifactStore
    from pipelines.cache import ArtifactStore
    from pipelines.dag import new_run_id

    return ArtifactStore(cache, run_id=new_run_id())


def executor_of(args: argparse.Namespace):  # noqa: ANN202 (an open_executor context manager)
    """The executor of `--scheduler`, `--workers` and `--timeout` (0: wait for workers forever)."""
    from pipelines.executor import open_executor

    return open_executor(args.scheduler, workers=args.workers,
                         no_worker_timeout_s=args.timeout if args.timeout > 0 else None)


def plan_force(stages: list[str]) -> frozenset[str]:
    """--force demo_data regenerates the demo data (before the plan) and recomputes every stage of it."""
    forced = set(stages)
    if "demo_data" in forced:
        forced = (forced - {"demo_data"}) | {"index"}
    return frozenset(forced)


def finish(result, run_json: Path) -> int:  # noqa: ANN001 - RunResult
    from pipelines.outcome import run_counts

    counts = run_counts(result)
    cities = (f"{counts['n_cities_done']} city map(s) done, {counts['n_cities_failed']} failed; "
              if counts["n_cities"] else "")
    log.info("%d scene(s) done, %d failed; %s%d stage(s) executed (%s) in %.1f s; %s", counts["n_scenes_done"],
             counts["n_scenes_failed"], cities, result.executed,
             ", ".join(f"{k} {v}" for k, v in result.executed_by_stage.items()) or "all cached", result.wall_s, run_json)
    for failure in result.failures:
        log.error("failed: scene %s, stage %s: %s", failure.scene_id, failure.stage, failure.message)
    return EXIT_FAILED_SCENES if result.failures else EXIT_OK

