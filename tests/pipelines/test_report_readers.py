"""The README's ways to read the report work as written: each snippet, taken from the README, in fresh
interpreters on a real build's scene_report.parquet, exits 0 every time (issue 18: the pandas reader it
showed before aborted at exit in about one run in ten)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
RUNS = 30
CHECK_TWO_ROWS = "\nassert list(report['scene_id']) == ['scene-0103', 'scene-0916'], report\n"


def _readme_snippet(module: str) -> str:
    """The README's python block that imports `module` and reads scene_report.parquet."""
    blocks = re.findall(r"```python\n(.*?)```", (REPO_ROOT / "README.md").read_text(), flags=re.S)
    found = [b for b in blocks if "scene_report.parquet" in b and re.search(rf"^import {module}\b", b, re.M)]
    assert len(found) == 1, f"the README should show one {module} snippet reading scene_report.parquet"
    return found[0]


@pytest.fixture(scope="module")
def report_folder(nuscenes_root, tmp_path_factory) -> Path:
    """A folder holding out/global-maps/ of a real (small) build, as the README's paths expect."""
    from pipelines.cli import main

    folder = tmp_path_factory.mktemp("reader")
    argv = ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
            "--predictor", "simulate", "--scheduler", "sync", "--no-progress", "--cache", str(folder / "cache"),
            "--out", str(folder / "out" / "global-maps")]
    assert main(argv) == 0
    return folder


def _run(snippet: str, folder: Path, check: str = "") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", snippet + check], cwd=folder, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONFAULTHANDLER": "1"})


@pytest.mark.slow
def test_the_readmes_pandas_snippet_exits_0_in_30_fresh_interpreters(report_folder):
    snippet = _readme_snippet("pyarrow")
    assert "to_pandas()" in snippet
    failures = [(done.returncode, done.stderr[-300:]) for done in (_run(snippet, report_folder, CHECK_TWO_ROWS)
                                                                     for _ in range(RUNS))
                if done.returncode != 0]
    assert failures == [], f"{len(failures)} of {RUNS} runs failed: {failures[:3]}"


@pytest.mark.slow
def test_the_readmes_duckdb_snippet_runs(report_folder):
    pytest.importorskip("duckdb", reason="duckdb comes with `make install` (requirements.txt)")
    done = _run(_readme_snippet("duckdb"), report_folder)
    assert done.returncode == 0, done.stderr
    assert "scene-0103" in done.stdout and "scene-0916" in done.stdout
