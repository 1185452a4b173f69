"""Command line: `python -m pipelines {extract,build-global-maps,train,demo-data} --help`.

Each command's options and its run live in its own module (`extract`, `build`, `train`,
`demo_data`); `common` holds what they share. `main` maps what a run raises to the exit statuses
of `common.EXIT_CODES_HELP`: 2 only for what is refused before the run starts (`UsageError`,
`SchedulerError`, `RunRefused`; each command turns the errors of its checks into a `UsageError`).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from pipelines.cli import build, demo_data, extract, train
from pipelines.cli.common import (EXIT_CODES_HELP, EXIT_FAILED_SCENES, EXIT_INTERRUPTED, EXIT_NO_WORKERS, EXIT_OK,
                                  EXIT_OUTPUT, EXIT_USAGE, TRACKER_CHOICES, HelpFormatter, UsageError, cli_logging)
from pipelines.cli.predictor import predict_config as _predict_config  # noqa: F401 - tests read it here

log = logging.getLogger("pipelines")

COMMANDS = {"extract": extract, "build-global-maps": build, "train": train, "demo-data": demo_data}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pipelines",
        description="histrackmap pipelines: extract vector-map GT, track, merge into global maps, score. "
                    "Every stage's output is an artifact in a content-addressed cache; a second run recomputes "
                    "nothing that did not change.", epilog=EXIT_CODES_HELP,
        formatter_class=HelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS.values():
        module.add_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run a command; returns the exit status (see EXIT_CODES_HELP)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from pipelines.cache import ArtifactError
    from pipelines.dag import RunRefused
    from pipelines.executor import NoWorkersError, SchedulerError
    from pipelines.outputs import OutputError
    from pipelines.stages.common import describe_error

    with cli_logging(args.verbose):
        try:
            return COMMANDS[args.command].run(args, argv)
        except (UsageError, SchedulerError, RunRefused) as error:
            log.error("%s", error)
            return EXIT_USAGE
        except (NoWorkersError, TimeoutError) as error:  # TimeoutError: the cluster stopped answering
            log.error("%s", describe_error(error) if isinstance(error, TimeoutError) else error)
            return EXIT_NO_WORKERS
        except (OutputError, ArtifactError, OSError) as error:  # a file missing mid-run included
            log.error("could not write or read the outputs or the cache: %s", describe_error(error))
            return EXIT_OUTPUT
        except ValueError as error:  # raised mid-run: the run failed (e.g. training on a split that failed)
            log.error("the run failed: %s", describe_error(error))
            return EXIT_FAILED_SCENES
        except KeyboardInterrupt:
            log.error("interrupted: the artifacts finished so far stay in the cache; the output folder is unchanged")
            return EXIT_INTERRUPTED


__all__ = ["EXIT_FAILED_SCENES", "EXIT_INTERRUPTED", "EXIT_NO_WORKERS", "EXIT_OK", "EXIT_OUTPUT", "EXIT_USAGE",
           "TRACKER_CHOICES", "UsageError", "build_parser", "main"]
