"""`python -m pipelines demo-data`: generate the embedded demo datasets into the cache."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from pipelines.cli.common import DEFAULT_CACHE

log = logging.getLogger("pipelines")


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    demo = commands.add_parser(
        "demo-data", help="write the embedded synthetic nuScenes and AV2 datasets into the cache",
        description="Generate the demo datasets (a seeded synthetic world written as real nuScenes and AV2 "
                    "datasets) into the artifact cache, once per seed and generator version, and print their roots.")
    demo.add_argument("--cache", type=Path, default=Path(DEFAULT_CACHE), metavar="DIR",
                      help="artifact store (default: %(default)s)")
    demo.add_argument("--seed", type=int, default=0, help="world seed (default: %(default)s)")
    demo.add_argument("--force", action="store_true", help="regenerate even if cached")
    demo.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return demo


def run(args: argparse.Namespace, argv: Sequence[str]) -> int:  # noqa: ARG001 - as every command
    from pipelines.cache import ArtifactStore
    from pipelines.stages.demo_data import run_demo_data

    ref = run_demo_data(ArtifactStore(args.cache), args.seed, force=args.force)
    log.info("demo data (seed %d) %s: %s", args.seed, "generated" if ref.executed else "cached", ref.path)
    for name, relative in sorted(ref.meta["roots"].items()):
        sys.stdout.write(f"{name}\t{Path(ref.path) / relative}\t{', '.join(ref.meta['splits'].get(name, []))}\n")
    return 0


