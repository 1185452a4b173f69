"""Compile the metrics' numba kernels into numba's on-disk cache: `python -m pipelines.jit_cache`
(`make install` runs it).

The chamfer, G-mAP and farthest-point kernels (`histrackmap.metrics.{chamfer,gmap,raster_global}`)
are `numba.njit(cache=True)`: compiled at their first call, then loaded from the cache (beside
their source, `__pycache__/*.nbi`) in ~0.1 s. On a fresh clone the first `evaluate` or `gap` task
of each worker compiled them: 3-7 s of CPU (18 s for one `gap` task of the first run, issue 23;
the other tasks 0.8-2.5 s). Each kernel is called here once on tiny inputs through the public
function the stages call, which gives it the argument types the stages give it, so their calls
find it compiled. Idempotent: a second run loads from the cache.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def warm_kernels() -> dict[str, dict[str, int]]:
    """Call every cached kernel once; per kernel, numba's cache hits and misses of this process."""
    from histrackmap.metrics import chamfer, gmap, raster_global

    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.5]])
    chamfer.nearest_gt(line[None], np.zeros(1, dtype=np.int64), (line + 0.1)[None], np.zeros(1, dtype=np.int64), 5.0)
    gmap.directed_cost([line], [line + 0.2], 5.0)
    raster_global.farthest_point_sampling(np.vstack([line, line + 3.0]), 3)
    kernels = {"chamfer._nearest_kernel": chamfer._nearest_kernel, "chamfer._directed_sum": chamfer._directed_sum,
               "chamfer._box_lower_sum": chamfer._box_lower_sum, "gmap._directed_cost_kernel": gmap._directed_cost_kernel,
               "raster_global._fps_kernel": raster_global._fps_kernel}
    return {name: {"hits": sum(kernel.stats.cache_hits.values()), "misses": sum(kernel.stats.cache_misses.values())}
            for name, kernel in kernels.items()}


def main() -> int:
    started = time.perf_counter()
    stats = warm_kernels()
    compiled = sorted(name for name, counts in stats.items() if counts["misses"])
    sys.stdout.write(f"jit_cache: {len(stats)} numba kernels ready ({len(compiled)} compiled now) in "
                     f"{time.perf_counter() - started:.1f} s\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
