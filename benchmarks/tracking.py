"""Speed of the history-map tracker (and, from the merge owner, of the merge).

    .venv/bin/python benchmarks/tracking.py [--frames 200] [--per-frame 100] [--repeats 3]

Runs on one core (BLAS, OpenMP and OpenCV threads pinned to 1 before numpy loads). Targets
(issue 4): tracker >= 200 frames/s at 100 predictions per frame on the 50x100 grid; merge
<= 0.5 s per 40-frame scene (`bench_merge`: tracked road-scene predictions, ~26 per frame).
Each part is one function printing its figure; `main` runs them all.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

from data_specs import predictions as predictions_spec  # noqa: E402
from data_specs.common import points_to_arrow  # noqa: E402
from histrackmap.geometry.polyline import resample_polyline  # noqa: E402
from histrackmap.geometry.se3 import inverse_se3, se2_matrix, transform_points_2d  # noqa: E402
from histrackmap.merge import MergeConfig, merge_scene  # noqa: E402
from histrackmap.predictors.tables import frames_table  # noqa: E402
from histrackmap.tracking import TrackerConfig, track_scene  # noqa: E402

cv2.setNumThreads(1)
SCENE = "bench-scene"


def synthetic_drive(n_frames: int, per_frame: int, seed: int = 0) -> tuple[pa.Table, pa.Table]:
    """A drive through a dense random world: `per_frame` noisy observations in every frame.

    World: short 20-point polylines (dividers / boundaries 6-15 m, crossings as closed 3x6 m
    rectangles) spread over the strip the ego drives through (1 m per frame, slowly weaving), dense
    enough that >= `per_frame` lie in the 60x30 ROI; each frame keeps the `per_frame` nearest, adds
    0.1 m point noise and a score in [0.5, 1].
    """
    rng = np.random.default_rng(seed)
    yaw = 0.05 * np.sin(np.arange(n_frames) / 15.0)
    poses = np.stack([se2_matrix(float(yaw[i]), float(i), 2.0 * float(np.sin(i / 20.0))) for i in range(n_frames)])
    strip_area = (n_frames + 80.0) * 40.0
    n_world = int(1.4 * per_frame * strip_area / (60.0 * 30.0))
    centres = np.column_stack([rng.uniform(-40, n_frames + 40, n_world), rng.uniform(-20, 20, n_world)])
    classes = rng.integers(0, 3, n_world).astype(np.int8)
    heading = rng.uniform(-np.pi, np.pi, n_world)
    length = rng.uniform(6.0, 15.0, n_world)
    t = np.linspace(-0.5, 0.5, 20)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    normal = np.stack([-direction[:, 1], direction[:, 0]], axis=1)
    bend = rng.normal(0.0, 0.05, n_world)
    lines = (centres[:, None] + (length[:, None] * t)[..., None] * direction[:, None]
             + (bend[:, None] * (length[:, None] * t) ** 2)[..., None] * normal[:, None])
    box = np.array([[-3, -1.5], [3, -1.5], [3, 1.5], [-3, 1.5], [-3, -1.5]], dtype=np.float64)
    box_line = np.concatenate([box[i] + (box[i + 1] - box[i]) * np.linspace(0, 1, 6)[:-1, None] for i in range(4)]
                              + [box[:1]])  # 21 points; keep 20 with the ring closed
    box_line = np.concatenate([box_line[:19], box_line[:1]])
    rotation = np.stack([direction, normal], axis=1)  # (n, 2, 2): rows = local axes
    crossings = centres[:, None] + box_line[None] @ rotation
    lines[classes == 0] = crossings[classes == 0]

    frame_rows, polylines, class_rows = [], [], []
    for index, local2global in enumerate(poses):
        g2l = inverse_se3(local2global)
        local_centres = transform_points_2d(g2l, centres)
        inside = np.flatnonzero((np.abs(local_centres[:, 0]) < 30) & (np.abs(local_centres[:, 1]) < 15))
        nearest = inside[np.argsort(np.hypot(*local_centres[inside].T))[:per_frame]]
        local = transform_points_2d(g2l, lines[nearest])
        local = local + rng.normal(0.0, 0.1, local.shape)
        local[classes[nearest] == 0, -1] = local[classes[nearest] == 0, 0]
        polylines.extend(local)
        frame_rows.append(np.full(len(nearest), index, dtype=np.int32))
        class_rows.append(classes[nearest])
    count = len(polylines)
    predictions = pa.table({
        "dataset": pa.array(["av2"] * count), "scene_id": pa.array([SCENE] * count),
        "frame_index": pa.array(np.concatenate(frame_rows)), "class_id": pa.array(np.concatenate(class_rows)),
        "score": pa.array(rng.uniform(0.5, 1.0, count).astype(np.float32)),
        "track_id": pa.nulls(count, pa.int64()), "points": points_to_arrow(polylines),
    }).cast(predictions_spec.SCHEMA)
    return frames_table("av2", SCENE, poses), predictions


def best_of(repeats: int, run):  # noqa: ANN001, ANN201 - any callable, its result
    """Run `run()` `repeats` times; its last result and the best wall and CPU seconds of one run."""
    best_wall = best_cpu = float("inf")
    out = None
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        out = run()
        best_wall = min(best_wall, time.perf_counter() - wall)
        best_cpu = min(best_cpu, time.process_time() - cpu)
    return out, best_wall, best_cpu


def tracker_benchmark(n_frames: int = 200, per_frame: int = 100, repeats: int = 3) -> float:
    """Frames per second of `track_scene` (table in, table out), best of `repeats`.

    Prints wall-clock and CPU-time rates: on a shared machine the CPU-time figure is the one-core
    speed (threads are pinned to 1, so CPU time is this process's single core).
    """
    frames, predictions = synthetic_drive(n_frames, per_frame)
    config = TrackerConfig()
    out, best_wall, best_cpu = best_of(repeats, lambda: track_scene(frames, predictions, config))
    fps = n_frames / best_cpu
    ids = out.column("track_id").to_numpy()
    lengths = np.bincount(ids - ids.min())
    lengths = lengths[lengths > 0]
    print(f"tracker: {fps:.0f} frames/s CPU time, {n_frames / best_wall:.0f} frames/s wall "
          f"({n_frames} frames, {len(predictions) / n_frames:.0f} predictions/frame, "
          f"grid {config.grid.height}x{config.grid.width}, {len(lengths)} tracks, "
          f"mean track length {lengths.mean():.1f} frames; target >= 200)")
    return fps


# --- merge (owner: merge helper) -------------------------------------------------------------


def tracked_road_scene(n_frames: int = 40, step_m: float = 2.5, noise_m: float = 0.15,
                       seed: int = 0) -> tuple[pa.Table, pa.Table]:
    """Tracked predictions of a drive down a gently bending road (track id = map element).

    World: 4 lane dividers and 2 kerbs along the road, every 35 m a cross street (two kerbs,
    three dividers each side) and two 3 x 18 m crossings. Each frame sees every element's part
    inside the 60 x 30 ROI as 20 points with a per-observation offset (sigma `noise_m`) and
    0.03 m point noise: ~26 observations per frame.
    """
    import shapely

    rng = np.random.default_rng(seed)
    length = n_frames * step_m + 80.0
    xs = np.linspace(-40.0, length, 300)
    bend = 6.0 * np.sin(xs / 60.0)
    world: list[tuple[int, np.ndarray]] = [(1, np.c_[xs, bend + y]) for y in (-5.25, -1.75, 1.75, 5.25)]
    world += [(2, np.c_[xs, bend + y]) for y in (-9.0, 9.0)]
    for x in np.arange(10.0, length, 35.0):
        c = float(np.interp(x, xs, bend))
        for side in (-1.0, 1.0):
            yy = np.linspace(9.5, 30.0, 30) * side
            world += [(2, np.c_[np.full(30, x + dx) + 0.02 * yy ** 2, yy + c]) for dx in (-6.0, 6.0)]
            world += [(1, np.c_[np.full(30, x + dx) + 0.02 * yy ** 2, yy + c]) for dx in (-3.0, 0.0, 3.0)]
        for x0 in (x - 9.0, x + 6.0):
            world.append((0, np.array([[x0, c - 9], [x0 + 3, c - 9], [x0 + 3, c + 9], [x0, c + 9], [x0, c - 9]])))
    slope = np.gradient(bend, xs)
    poses = np.stack([se2_matrix(float(np.arctan(np.interp(i * step_m, xs, slope))), i * step_m,
                                 float(np.interp(i * step_m, xs, bend))) for i in range(n_frames)])
    rows: list[tuple[int, int, int, np.ndarray]] = []
    for frame, local2global in enumerate(poses):
        global2local = inverse_se3(local2global)
        for track, (cls, polyline) in enumerate(world):
            clipped = shapely.clip_by_rect(shapely.linestrings(transform_points_2d(global2local, polyline)),
                                           -30.0, -15.0, 30.0, 15.0)
            for part in getattr(clipped, "geoms", [clipped]):
                if part.is_empty or part.length < 0.5:
                    continue
                points = resample_polyline(shapely.get_coordinates(part), 20)
                points = points + rng.normal(0.0, noise_m, (1, 2)) + rng.normal(0.0, 0.03, points.shape)
                rows.append((frame, cls, track, points))
    count = len(rows)
    predictions = pa.table({
        "dataset": pa.array(["av2"] * count), "scene_id": pa.array([SCENE] * count),
        "frame_index": pa.array(np.array([r[0] for r in rows], dtype=np.int32)),
        "class_id": pa.array(np.array([r[1] for r in rows], dtype=np.int8)),
        "score": pa.array(rng.uniform(0.5, 1.0, count).astype(np.float32)),
        "track_id": pa.array(np.array([r[2] for r in rows], dtype=np.int64)),
        "points": points_to_arrow([r[3] for r in rows]),
    }).cast(predictions_spec.SCHEMA)
    return frames_table("av2", SCENE, poses), predictions


def bench_merge(n_frames: int = 40, repeats: int = 3) -> float:
    """Seconds of `merge_scene` for one tracked scene of `n_frames` frames (table in, table out)."""
    frames, predictions = tracked_road_scene(n_frames)
    config = MergeConfig()
    merge_scene(frames, predictions, config)  # first call pays the imports
    out, best, best_cpu = best_of(repeats, lambda: merge_scene(frames, predictions, config))
    classes = np.bincount(out.column("class_id").to_numpy(), minlength=3)
    print(f"merge: {best:.3f} s/scene wall, {best_cpu:.3f} s CPU ({n_frames} frames, {len(predictions) / n_frames:.1f} observations/frame, "
          f"{predictions.num_rows} observations -> {out.num_rows} pieces: {classes[1]} dividers, "
          f"{classes[2]} boundaries, {classes[0]} crossings; target <= 0.5 s per 40-frame scene)")
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--per-frame", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--merge-frames", type=int, default=40, help="frames of the merge benchmark's scene")
    args = parser.parse_args()
    tracker_benchmark(args.frames, args.per_frame, args.repeats)
    bench_merge(args.merge_frames, args.repeats)


if __name__ == "__main__":
    main()
