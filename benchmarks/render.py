"""Camera rendering speed on one core at the demo resolution, and the demo datasets' wall time.

    .venv/bin/python benchmarks/render.py [--skip-demo]

Prints images/s for a 20 s nuScenes scene (6 cameras, 480x270, 2 Hz) and an AV2 log stretch
(7 ring cameras, 410x310 / 310x410, 10 Hz), each counting the renderer's set-up and all texture
painting, with and without JPEG encoding; then the wall time and size of `write_demo_datasets`.
Target: >= 50 images/s on one core; demo <= 3 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from histrackmap.synthetic.config import DriveConfig
from histrackmap.synthetic.demo import demo_world, write_demo_datasets
from histrackmap.synthetic.nuscenes_rig import CameraRig
from histrackmap.synthetic.paint import paint_map_from_world
from histrackmap.synthetic.render import RenderStyle, SceneRenderer, encode_jpeg
from histrackmap.synthetic.rig import RING_CAMERAS, Av2Rig, nuscenes_cameras
from histrackmap.synthetic.route import plan_drive


def _rate(cameras, times_s: np.ndarray, world, seed: int, ground_z: float, encode: bool) -> tuple[float, int]:  # noqa: ANN001
    paint = paint_map_from_world(world)
    drive = plan_drive(world, DriveConfig(duration_s=float(times_s[-1]) + 0.1), np.random.default_rng(seed))
    poses = drive.poses_at(times_s)
    start = time.perf_counter()
    renderer = SceneRenderer(paint, cameras, RenderStyle.from_seed(seed), ground_z_m=ground_z)
    count = 0
    for pose in poses:
        for camera in cameras:
            image = renderer.render(camera.name, pose, noise_seed=count)
            if encode:
                encode_jpeg(image, 85)
            count += 1
    return count / (time.perf_counter() - start), count


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-demo", action="store_true", help="only the single-core rendering figures")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    world = demo_world(0, "nuscenes")
    nuscenes = nuscenes_cameras(CameraRig.nuscenes_default(480, 270))
    av2 = Av2Rig(0.2).cameras(RING_CAMERAS)
    for label, cameras, times, ground in (("nuScenes 6 cams 480x270, 20 s at 2 Hz", nuscenes, np.arange(0.0, 20.0, 0.5), 0.0),
                                          ("AV2 7 ring cams 410x310, 5 s at 10 Hz", av2, np.arange(0.0, 5.0, 0.1), -0.33)):
        for encode in (False, True):
            rate, count = _rate(cameras, times, world, 1, ground, encode)
            print(f"render {label}{' + JPEG' if encode else ''}: {rate:.0f} images/s on one core ({count} images)")
    if args.skip_demo:
        return 0
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        demo = write_demo_datasets(Path(folder) / "demo", seed=0)
        wall = time.perf_counter() - start
        files = [p for p in demo.root.rglob("*") if p.is_file()]
        size = sum(p.stat().st_size for p in files)
        images = sum(p.suffix == ".jpg" for p in files)
        print(f"demo-data: {wall:.1f} s wall on {min(2, os.cpu_count() or 1)} processes, {size / 1e6:.0f} MB, "
              f"{len(files)} files ({images} images), scenes {demo.scenes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
