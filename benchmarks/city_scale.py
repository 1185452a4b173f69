"""City fusion and scoring at the size of nuScenes val, without the per-scene stages: 150 scenes x 40
keyframes driving one synthetic street grid, each scene's global map and GT made directly.

    .venv/bin/python benchmarks/city_scale.py [--scenes 150] [--keyframes 40] [--json FILE]

The world: a grid of streets every 120 m over 1.2 km x 1.2 km, each with two lane dividers and two
kerbs, crossings at the intersections. A scene drives a random route of `--keyframes` keyframes
(5 m apart, turning at intersections, 60 x 30 m ROI). Its GT tracks are the world's elements cut
to its driven area (as the `gap` stage gives them); its global map (as the `merge` stage gives it)
the same with 0.15 m point noise, a 0.3 m offset per element, 10 % of the elements missed, 5 %
false positives and random scores. Measured in a fresh child process: every fold step and the
score over the first N - 1 scenes (cold), then the N-th scene added (one step and the score), wall
time and peak RSS. Goals (issue 17): cold <= 60 s on 2 cores, <= 2 GiB, the added scene <= 5 %.
`benchmarks/city.py` measures the same on benchmarks/pipeline.py's generated dataroot (camera
images and all per-scene stages first: hours on a loaded 2-core machine).

Measured (2 shared cores, issue 17): cold 1782 s, the added scene 21.8 s (1.2 %) at load 10-17;
cold 411 s (fold 276 s, score 134 s), added 119 s (29 %) at load 6-10; peak RSS 303 MiB.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
from city import GOALS, write_figures  # noqa: E402  (issue 17's scale goals, one definition)

SPACING_M, N_STREETS = 120.0, 11


def world():  # noqa: ANN201 - list of (class id, shapely geometry)
    import shapely

    elements = []
    extent = SPACING_M * (N_STREETS - 1)
    for k in range(N_STREETS):
        c = k * SPACING_M
        for offset, cls in ((1.75, 1), (-1.75, 1), (7.0, 2), (-7.0, 2)):
            elements.append((cls, shapely.LineString([(-20, c + offset), (extent + 20, c + offset)])))
            elements.append((cls, shapely.LineString([(c + offset, -20), (c + offset, extent + 20)])))
        for j in range(N_STREETS):
            x, y = c, j * SPACING_M
            elements.append((0, shapely.box(x + 9, y - 6.5, x + 13, y + 6.5)))
            elements.append((0, shapely.box(x - 6.5, y + 9, x + 6.5, y + 13)))
    return elements


def route(rng, n_keyframes: int):  # noqa: ANN001, ANN201 - (F, 4, 4) poses
    import numpy as np

    from histrackmap.geometry.se3 import se2_matrix

    node = rng.integers(0, N_STREETS, 2).astype(float)
    heading = rng.integers(0, 4)
    position = node * SPACING_M
    poses = []
    directions = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=float)
    step = 5.0
    for _ in range(n_keyframes):
        poses.append(se2_matrix(float(heading) * np.pi / 2, *(position - 1.75 * directions[(heading + 1) % 4])))
        nxt = position + step * directions[heading]
        if np.any(nxt < 0) or np.any(nxt > SPACING_M * (N_STREETS - 1)):
            heading = (heading + 2) % 4
        elif np.allclose(nxt % SPACING_M, 0) and rng.random() < 0.5:
            heading = (heading + rng.choice([1, 3])) % 4
        position = position + step * directions[heading]
    return np.stack(poses)


def scenes(n_scenes: int, n_keyframes: int, seed: int = 0):  # noqa: ANN201
    """Per scene: (scene id, frames table, global_map table, GT tracks)."""
    import numpy as np
    import pyarrow as pa
    import shapely

    import data_specs.frames
    from data_specs.common import poses_to_arrow
    from data_specs.global_map import SCHEMA
    from histrackmap.city.region import driven_area
    from histrackmap.merge.geoparquet import with_geo_metadata
    from histrackmap.types import Roi

    rng = np.random.default_rng(seed)
    elements = world()
    out = []
    for k in range(n_scenes):
        scene_id = f"scene-{k:04d}"
        poses = route(rng, n_keyframes)
        n = len(poses)
        frames = data_specs.frames.validate(pa.table({
            "dataset": ["nuscenes"] * n, "scene_id": [scene_id] * n, "frame_index": pa.array(np.arange(n), pa.int32()),
            "timestamp_ns": pa.array(k * 10**12 + np.arange(n, dtype=np.int64) * 500_000_000),
            "sample_token": [f"{scene_id}-{i}" for i in range(n)], "location": ["grid"] * n,
            "local2global": poses_to_arrow(poses), "ego2global": poses_to_arrow(poses),
            "cameras": pa.array([[] for _ in range(n)], pa.list_(data_specs.frames.CAMERA_TYPE))}))
        area = driven_area(poses, Roi())
        tracks, rows = [], []
        for track, (cls, geometry) in enumerate(elements):
            cut = shapely.intersection(geometry, area)
            for part in shapely.get_parts(cut):
                if (cls == 0 and part.geom_type == "Polygon" and part.area > 1.0) or \
                        (cls != 0 and part.geom_type == "LineString" and part.length > 1.0):
                    tracks.append((cls, track, part))
                    if rng.random() < 0.1:
                        continue
                    coords = shapely.get_coordinates(part.exterior if cls == 0 else part)
                    dense = shapely.get_coordinates(shapely.segmentize(shapely.LineString(coords), 2.0))
                    noisy = dense + rng.normal(0, 0.3, 2) + rng.normal(0, 0.15, dense.shape)
                    if cls == 0:
                        noisy[-1] = noisy[0]
                    rows.append((cls, float(rng.uniform(0.3, 1.0)),
                                 shapely.Polygon(noisy) if cls == 0 else shapely.LineString(noisy)))
        for _ in range(max(1, len(rows) // 20)):  # false positives
            start = poses[rng.integers(n), :2, 3] + rng.normal(0, 10, 2)
            rows.append((1, float(rng.uniform(0.1, 0.6)), shapely.LineString([start, start + rng.normal(0, 8, 2)])))
        rows = [r for r in rows if r[2].is_valid and not r[2].is_empty]
        table = pa.table({
            "dataset": ["nuscenes"] * len(rows), "scene_id": [scene_id] * len(rows),
            "instance_id": pa.array(np.arange(len(rows)), pa.int64()), "class_id": pa.array([r[0] for r in rows], pa.int8()),
            "score": pa.array([r[1] for r in rows], pa.float32()), "n_frames": pa.array([n] * len(rows), pa.int32()),
            "first_frame": pa.array([0] * len(rows), pa.int32()), "last_frame": pa.array([n - 1] * len(rows), pa.int32()),
            "geometry": pa.array([shapely.to_wkb(r[2]) for r in rows], pa.binary())}, schema=SCHEMA)
        out.append((scene_id, frames, with_geo_metadata(table, "nuscenes map frame (grid)"), tracks))
    return out


def child(n_scenes: int, n_keyframes: int, first: int) -> dict:
    """Fold the first `first` scenes and score (timed from the first fold), then the next one."""
    from histrackmap.city.config import CityConfig
    from histrackmap.city.fold import fold_scene
    from histrackmap.city.gt import CityGT, fold_gt_tracks
    from histrackmap.city.metrics import city_metrics
    from histrackmap.city.score_inputs import ScoreInputs
    from histrackmap.city.state import CityMap
    from histrackmap.metrics.config import MetricsConfig

    data = scenes(n_scenes, n_keyframes)
    made = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    city, gt, config = CityMap("nuscenes", "grid", "nuscenes map frame (grid)"), CityGT("nuscenes", "grid"), CityConfig()
    city_metrics(CityMap("nuscenes", "grid", "f"), CityGT("nuscenes", "grid"), MetricsConfig())  # imports, kernels
    started, cpu_started = time.perf_counter(), time.process_time()
    fold_s = 0.0
    for scene_id, frames, scene_map, tracks in data[:first]:
        t = time.perf_counter()
        city, _ = fold_scene(city, scene_id, scene_map, frames, config)
        gt = fold_gt_tracks(gt, scene_id, tracks, frames.num_rows)
        fold_s += time.perf_counter() - t
    t = time.perf_counter()
    inputs = ScoreInputs(MetricsConfig())  # the per-element score inputs, kept for the next score
    scores = city_metrics(city, gt, MetricsConfig(), inputs=inputs)
    score_s = time.perf_counter() - t
    cold_inputs = dict(inputs.last)
    cold = time.perf_counter() - started
    cold_cpu = time.process_time() - cpu_started
    scene_id, frames, scene_map, tracks = data[first]
    t, cpu = time.perf_counter(), time.process_time()
    city2, _ = fold_scene(city, scene_id, scene_map, frames, config)
    gt2 = fold_gt_tracks(gt, scene_id, tracks, frames.num_rows)
    step_s = time.perf_counter() - t
    scores2 = city_metrics(city2, gt2, MetricsConfig(), inputs=inputs)
    added = time.perf_counter() - t
    added_cpu = time.process_time() - cpu
    return {"scenes": first, "keyframes": n_keyframes, "cold_s": round(cold, 2), "fold_s": round(fold_s, 2),
            "score_s": round(score_s, 2), "added_scene_s": round(added, 2), "added_fold_step_s": round(step_s, 2),
            "added_scene_fraction": round(added / cold, 4),
            "cold_cpu_s": round(cold_cpu, 2), "added_scene_cpu_s": round(added_cpu, 2),
            "added_scene_cpu_fraction": round(added_cpu / cold_cpu, 4),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            "rss_after_making_the_scenes_mib": round(made, 1), "n_elements": len(city.elements), "n_gt": len(gt.elements),
            "GmAP": scores["all"]["GmAP"], "by_drives": {b: scores["by_drives"][b]["GmAP"] for b in ("1", "2-3", "4+")},
            "GMN_mGAP": scores["all"]["GMN_mGAP"], "GmAP_after_added": scores2["all"]["GmAP"],
            "GMN_mGAP_after_added": scores2["all"]["GMN_mGAP"],
            "score_inputs_cold": cold_inputs, "score_inputs_added": dict(inputs.last),
            "load": [round(x, 2) for x in os.getloadavg()]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--keyframes", type=int, default=40)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        sys.stdout.write(json.dumps(child(args.scenes + 1, args.keyframes, args.scenes)) + "\n")
        return
    output = subprocess.run([sys.executable, __file__, "--child", "--scenes", str(args.scenes), "--keyframes",
                             str(args.keyframes)], check=True, capture_output=True, text=True).stdout
    figures = json.loads(output.strip().splitlines()[-1])
    figures["goals"] = GOALS
    write_figures(figures, figures["cold_s"], figures["peak_rss_mib"], args.json)


if __name__ == "__main__":
    main()
