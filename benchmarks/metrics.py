"""Speed and memory of mAP, C-mAP and G-mAP (issue 3).

    .venv/bin/python benchmarks/metrics.py [--scenes 10] [--frames 40] [--per-frame 100] [--baseline]
    .venv/bin/python benchmarks/metrics.py --scenes 150          # 6,000 frames: the peak RSS target

Runs on one core (BLAS / OpenMP / OpenCV threads pinned to 1 before numpy loads). Workload: each
scene is a 40-frame drive along a gently curving 4-lane road (3 divider lines) (dividers in 30 m dashes, boundaries,
side streets, crosswalks every 45 m), ~12 GT instances per frame; 100 predictions per frame with
20 points each: a noisy copy of every GT (score 0.5-1), duplicates farther off (0.1-0.6), and
clutter near and away from the road (0-0.3); prediction track ids follow the GT tracks (a few
switches). The global map for G-mAP is the world's elements with noise, some split in two, and
clutter. Scenes are generated and evaluated one at a time; their match records are kept and
pooled at the end, as the report stage does.

Targets: mAP <= 10 ms per frame, C-mAP <= 20 ms per frame, G-mAP <= 1 s per scene, peak RSS
<= 1 GiB for 6,000 frames. `--baseline` also times a straightforward per-frame implementation
(shapely interpolation point by point, all-pairs torch.cdist, Python loops), the way MapTracker's
evaluation code works, on the first scene.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import shapely  # noqa: E402
from shapely.geometry import LineString, Polygon  # noqa: E402

from data_specs import frames as frames_spec  # noqa: E402
from data_specs import global_map as global_map_spec  # noqa: E402
from data_specs import gt_instances as gt_spec  # noqa: E402
from data_specs import predictions as pred_spec  # noqa: E402
from data_specs.common import points_to_arrow, poses_to_arrow  # noqa: E402
from histrackmap.geometry.polyline import resample_polyline  # noqa: E402
from histrackmap.geometry.se3 import inverse_se3, se2_matrix, transform_points_2d  # noqa: E402
from histrackmap.metrics import MetricsConfig, evaluate_scene, pool  # noqa: E402

cv2.setNumThreads(1)


def _road(x: np.ndarray, phase: float) -> np.ndarray:
    return 6.0 * np.sin(x / 70.0 + phase)


def world_elements(rng: np.random.Generator, length_m: float) -> list[tuple[int, np.ndarray]]:
    """(class_id, global polyline) of a road: lane dividers in dashes, two boundaries, side streets,
    crosswalks (closed rectangles across the road)."""
    phase = float(rng.uniform(0, 6.28))
    xs = np.arange(-60.0, length_m + 60.0, 2.0)
    centre = _road(xs, phase)
    elements: list[tuple[int, np.ndarray]] = []
    for offset in (-3.5, 0.0, 3.5):
        start = -60.0
        while start < length_m + 60.0:
            stop = start + rng.uniform(25.0, 40.0)
            sel = (xs >= start) & (xs <= stop)
            if sel.sum() >= 2:
                elements.append((1, np.stack([xs[sel], centre[sel] + offset], axis=1)))
            start = stop + rng.uniform(1.0, 4.0)
    for offset in (-7.0, 7.0):
        elements.append((2, np.stack([xs, centre + offset], axis=1)))
    for x in np.arange(20.0, length_m, 60.0):
        side = float(rng.choice([-1.0, 1.0]))
        y0 = _road(np.array([x]), phase)[0] + side * 7.0
        elements.append((2, np.array([[x - 6, y0], [x - 6, y0 + side * 25]])))
        elements.append((2, np.array([[x + 6, y0], [x + 6, y0 + side * 25]])))
    for x in np.arange(35.0, length_m, 45.0):
        y = _road(np.array([x]), phase)[0]
        elements.append((0, np.array([[x - 2, y - 8], [x + 2, y - 8], [x + 2, y + 8], [x - 2, y + 8], [x - 2, y - 8]])))
    return elements


def make_scene(rng: np.random.Generator, index: int, n_frames: int, per_frame: int):  # noqa: ANN201
    """frames, gt_instances, predictions (with track ids) and global_map tables of one scene."""
    scene_id = f"bench-{index:04d}"
    step = 4.5
    elements = world_elements(rng, n_frames * step)
    road = next(p for c, p in elements if c == 2)  # the right boundary: the ego drives in the right lane
    poses = []
    for f in range(n_frames):
        x = f * step
        k = np.searchsorted(road[:, 0], x)
        dy = road[min(k + 1, len(road) - 1), 1] - road[max(k - 1, 0), 1]
        yaw = float(np.arctan2(dy, 4.0))
        poses.append(se2_matrix(yaw, x, float(np.interp(x, road[:, 0], road[:, 1]) + 7.0 - 1.75)))
    roi = shapely.box(-30, -15, 30, 15)
    gt_rows, pred_rows = [], []
    next_clutter_track = 10_000
    for f, pose in enumerate(poses):
        local_SE3_global = inverse_se3(pose)
        local_gt = []
        for track, (c, pts) in enumerate(elements):
            local = transform_points_2d(local_SE3_global, pts)
            if local[:, 0].min() > 30 or local[:, 0].max() < -30:
                continue
            geom = Polygon(local) if c == 0 else LineString(local)
            clipped = shapely.intersection(geom, roi)
            if clipped.is_empty:
                continue
            parts = list(getattr(clipped, "geoms", [clipped]))
            for part in parts:
                coords = shapely.get_coordinates(part.exterior if c == 0 else part)
                if len(coords) >= 2:
                    local_gt.append((c, coords, track))
        for c, coords, track in local_gt:
            gt_rows.append((f, c, coords, track))
        budget = per_frame
        for c, coords, track in local_gt:  # one good detection per GT, a switch now and then
            shaped = resample_polyline(coords, 20) + rng.normal(0, 0.25, 2) + rng.normal(0, 0.05, (20, 2))
            switched = track + 5000 if rng.uniform() < 0.05 else track
            pred_rows.append((f, c, float(rng.uniform(0.5, 1.0)), shaped, switched))
            budget -= 1
        for _ in range(min(budget, len(local_gt))):  # duplicates
            c, coords, track = local_gt[int(rng.integers(len(local_gt)))]
            shaped = resample_polyline(coords, 20) + rng.normal(0, 1.0, 2) + rng.normal(0, 0.1, (20, 2))
            pred_rows.append((f, c, float(rng.uniform(0.1, 0.6)), shaped, track + 20000))
            budget -= 1
        while budget > 0:  # clutter: half near the road elements, half anywhere in the ROI
            if local_gt and rng.uniform() < 0.5:
                c, coords, _ = local_gt[int(rng.integers(len(local_gt)))]
                shaped = resample_polyline(coords, 20)[:int(rng.integers(5, 20))] + rng.normal(0, 3.0, 2)
                shaped = resample_polyline(shaped, 20)
            else:
                c = int(rng.integers(0, 3))
                start = rng.uniform([-28, -13], [28, 13])
                shaped = resample_polyline(start + np.cumsum(rng.normal(0, 2.0, (4, 2)), axis=0), 20)
            pred_rows.append((f, c, float(rng.uniform(0.0, 0.3)), shaped, next_clutter_track))
            next_clutter_track += 1
            budget -= 1
    global_rows = []
    for track, (c, pts) in enumerate(elements):
        noisy = pts + rng.normal(0, 0.3, 2)
        pieces = [noisy] if rng.uniform() > 0.3 or c == 0 or len(noisy) < 6 else np.array_split(noisy, 2)
        for piece in pieces:
            geom = Polygon(piece) if c == 0 else LineString(piece)
            global_rows.append((c, float(rng.uniform(0.3, 1.0)), geom))
    for _ in range(20):
        start = rng.uniform([-30, -40], [n_frames * step + 30, 40])
        global_rows.append((int(rng.integers(1, 3)), float(rng.uniform(0.0, 0.5)),
                            LineString(start + np.cumsum(rng.normal(0, 5.0, (5, 2)), axis=0))))
    return _tables(scene_id, poses, gt_rows, pred_rows, global_rows)


def _tables(scene_id, poses, gt_rows, pred_rows, global_rows):  # noqa: ANN001, ANN202
    n = len(poses)
    pose_arr = poses_to_arrow(np.stack(poses))
    frames = pa.table({
        "dataset": ["nuscenes"] * n, "scene_id": [scene_id] * n, "frame_index": pa.array(np.arange(n), pa.int32()),
        "timestamp_ns": pa.array(np.arange(n, dtype=np.int64) * 500_000_000), "sample_token": [str(i) for i in range(n)],
        "location": ["bench"] * n, "local2global": pose_arr, "ego2global": pose_arr,
        "cameras": pa.array([[] for _ in range(n)], pa.list_(frames_spec.CAMERA_TYPE)),
    }, schema=frames_spec.SCHEMA)
    gt = pa.table({
        "dataset": ["nuscenes"] * len(gt_rows), "scene_id": [scene_id] * len(gt_rows),
        "frame_index": pa.array([r[0] for r in gt_rows], pa.int32()), "class_id": pa.array([r[1] for r in gt_rows], pa.int8()),
        "points": points_to_arrow([r[2] for r in gt_rows]), "gt_track_id": pa.array([r[3] for r in gt_rows], pa.int64()),
    }, schema=gt_spec.SCHEMA)
    pred = pa.table({
        "dataset": ["nuscenes"] * len(pred_rows), "scene_id": [scene_id] * len(pred_rows),
        "frame_index": pa.array([r[0] for r in pred_rows], pa.int32()),
        "class_id": pa.array([r[1] for r in pred_rows], pa.int8()),
        "score": pa.array([r[2] for r in pred_rows], pa.float32()), "track_id": pa.array([r[4] for r in pred_rows], pa.int64()),
        "points": points_to_arrow([r[3] for r in pred_rows]),
    }, schema=pred_spec.SCHEMA)
    m = len(global_rows)
    gmap = pa.table({
        "dataset": ["nuscenes"] * m, "scene_id": [scene_id] * m, "instance_id": pa.array(np.arange(m), pa.int64()),
        "class_id": pa.array([r[0] for r in global_rows], pa.int8()),
        "score": pa.array([r[1] for r in global_rows], pa.float32()), "n_frames": pa.array([1] * m, pa.int32()),
        "first_frame": pa.array([0] * m, pa.int32()), "last_frame": pa.array([0] * m, pa.int32()),
        "geometry": pa.array([shapely.to_wkb(r[2]) for r in global_rows], pa.binary()),
    }, schema=global_map_spec.SCHEMA)
    meta = global_map_spec.geo_metadata("bench", ["LineString", "Polygon"], None)
    gmap = gmap.replace_schema_metadata({**(gmap.schema.metadata or {}), **meta})
    return frames, gt, pred, gmap


def baseline_map_ms_per_frame(frames: pa.Table, gt: pa.Table, pred: pa.Table, n_frames: int) -> float:
    """Per frame and class: shapely interpolation point by point, all-pairs torch.cdist, a Python
    loop over the ranked predictions (MapTracker's way of computing mAP), on `n_frames` frames."""
    import torch

    from data_specs.common import points_to_list

    torch.set_num_threads(1)
    gt_frame, gt_cls = gt["frame_index"].to_numpy(), gt["class_id"].to_numpy()
    pr_frame, pr_cls, pr_score = pred["frame_index"].to_numpy(), pred["class_id"].to_numpy(), pred["score"].to_numpy()
    gt_pts, pr_pts = points_to_list(gt["points"]), points_to_list(pred["points"])

    def interp(points: np.ndarray) -> np.ndarray:
        geom = LineString(points).simplify(0.0)
        return np.array([geom.interpolate(d).coords[0] for d in np.linspace(0, geom.length, 200)])

    started = time.perf_counter()
    for f in range(n_frames):
        for c in range(3):
            g = [interp(gt_pts[i]) for i in np.flatnonzero((gt_frame == f) & (gt_cls == c))]
            p_idx = np.flatnonzero((pr_frame == f) & (pr_cls == c))
            p = [interp(pr_pts[i]) for i in p_idx]
            if not g or not p:
                continue
            a, b = torch.tensor(np.stack(p)), torch.tensor(np.stack(g))
            d = torch.cdist(a.reshape(-1, 2), b.reshape(-1, 2)).reshape(len(p), 200, len(g), 200)
            cd = ((d.min(-1)[0].mean(1) + d.min(1)[0].mean(-1)) / 2).numpy()
            for tau in (0.5, 1.0, 1.5):
                covered = np.zeros(len(g), dtype=bool)
                for i in np.argsort(-pr_score[p_idx], kind="stable"):
                    j = int(np.argmin(cd[i]))
                    if cd[i, j] <= tau and not covered[j]:
                        covered[j] = True
    return (time.perf_counter() - started) / n_frames * 1000.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--per-frame", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--baseline", action="store_true", help="also time the straightforward implementation")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    configs = {name: MetricsConfig(metrics=(name,)) for name in ("map", "cmap", "gmap")}
    seconds = {name: 0.0 for name in configs}  # CPU time of this process (one core)
    wall = {name: 0.0 for name in configs}
    kept = {name: [] for name in configs}
    n_gt = n_pred = n_frames = 0
    warm = make_scene(np.random.default_rng(12345), 9999, 3, 20)  # compile / load the kernels first
    for config in configs.values():
        evaluate_scene(*warm[:3], warm[3], config)
    baseline = None
    for s in range(args.scenes):
        frames, gt, pred, gmap = make_scene(rng, s, args.frames, args.per_frame)
        n_gt, n_pred, n_frames = n_gt + gt.num_rows, n_pred + pred.num_rows, n_frames + frames.num_rows
        for name, config in configs.items():
            started, started_wall = time.process_time(), time.perf_counter()
            kept[name].append(evaluate_scene(frames, gt, pred, gmap if name == "gmap" else None, config))
            seconds[name] += time.process_time() - started
            wall[name] += time.perf_counter() - started_wall
        if args.baseline and s == 0:
            baseline = baseline_map_ms_per_frame(frames, gt, pred, min(5, args.frames))
    started = time.perf_counter()
    summaries = {name: pool(results) for name, results in kept.items()}
    pool_s = time.perf_counter() - started
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"workload: {args.scenes} scenes x {args.frames} frames = {n_frames} frames, "
          f"{n_gt / n_frames:.1f} GT and {n_pred / n_frames:.1f} predictions per frame")
    print("CPU time of this process (wall clock in brackets; it is larger when the machine is shared)")
    print(f"mAP    {seconds['map'] / n_frames * 1000:7.2f} ms/frame ({wall['map'] / n_frames * 1000:.2f})   "
          f"target <= 10   pooled mAP {summaries['map'].mean('map'):.4f}")
    print(f"C-mAP  {seconds['cmap'] / n_frames * 1000:7.2f} ms/frame ({wall['cmap'] / n_frames * 1000:.2f})   "
          f"target <= 20   pooled C-mAP {summaries['cmap'].mean('cmap'):.4f}")
    print(f"G-mAP  {seconds['gmap'] / args.scenes:7.3f} s/scene  ({wall['gmap'] / args.scenes:.3f})   "
          f"target <= 1    pooled G-mAP {summaries['gmap'].mean('gmap'):.4f}")
    print(f"pool   {pool_s * 1000:7.1f} ms for all scenes and metrics")
    print(f"peak RSS {peak_mib:7.1f} MiB for {n_frames} frames (target <= 1024 MiB for 6000)")
    if baseline is not None:
        ours = seconds["map"] / n_frames * 1000
        print(f"baseline (MapTracker-style loops) mAP {baseline:8.1f} ms/frame: {baseline / ours:.0f}x slower")


if __name__ == "__main__":
    main()
