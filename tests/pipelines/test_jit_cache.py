"""`python -m pipelines.jit_cache` (run by `make install`) compiles the metrics' numba kernels once, and
a later process that scores a scene (the `gap` stage's GAP, the chamfer matching of `evaluate`) finds
them compiled: the first run of a fresh clone no longer compiles them in its first tasks (issue 23
item 6: one `gap` task took 18 s where the others took 0.8-2.5 s)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]

SCORE_A_SCENE = """
import json
import numpy as np
import shapely
from histrackmap.metrics import chamfer, gap, gmap
from pipelines.jit_cache import warm_kernels
gt = [shapely.get_coordinates(shapely.LineString([(0, 0), (10, 0), (20, 2)]))]
preds = [shapely.get_coordinates(shapely.LineString([(0, 0.3), (10, 0.2), (20, 2.4)])), np.array([[5.0, 5.0], [9.0, 5.0]])]
gap.gap_records(preds, np.array([0.9, 0.4]), gap.clip_gt(gt, None), (0.5, 1.0, 1.5))
pts = np.stack([np.linspace(0, 20, 20), np.zeros(20)], -1)
chamfer.nearest_gt(np.stack([pts, pts + 1.0]), np.zeros(2, dtype=np.int64), pts[None], np.zeros(1, dtype=np.int64), 1.5)
kernels = (chamfer._nearest_kernel, gmap._directed_cost_kernel)
print(json.dumps({"scored_misses": sum(sum(k.stats.cache_misses.values()) for k in kernels)}))
print(json.dumps(warm_kernels()))
"""


def run(code: list[str], cache: Path) -> str:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "NUMBA_CACHE_DIR": str(cache)}
    return subprocess.run([sys.executable, *code], env=env, cwd=REPO_ROOT, capture_output=True, text=True,
                          check=True, timeout=300).stdout


def test_kernels_compiled_at_install_are_found_by_a_run(tmp_path: Path) -> None:
    cache = tmp_path / "numba-cache"
    assert "5 numba kernels ready (5 compiled now)" in run(["-m", "pipelines.jit_cache"], cache)
    assert "(0 compiled now)" in run(["-m", "pipelines.jit_cache"], cache)
    scored, warm = run(["-c", SCORE_A_SCENE], cache).strip().splitlines()[-2:]
    assert json.loads(scored) == {"scored_misses": 0}
    assert all(counts["misses"] == 0 for counts in json.loads(warm).values())


def test_without_the_install_step_a_run_compiles_them(tmp_path: Path) -> None:
    """The check above can fail: on an empty cache scoring a scene compiles the kernels."""
    scored = run(["-c", SCORE_A_SCENE], tmp_path / "empty").strip().splitlines()[-2]
    assert json.loads(scored)["scored_misses"] >= 1
