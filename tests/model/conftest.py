"""Tiny model sizes and a tiny generated scene (real PNG images, real Parquet) for tests/model."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest
import shapely
import torch

from data_specs import frames as frames_spec
from data_specs import gt_instances as gt_spec
from data_specs.common import points_to_arrow, poses_to_arrow, write_table
from histrackmap.geometry.se3 import inverse_se3, se2_matrix
from histrackmap.model.config import ModelConfig

IMAGE_W, IMAGE_H = 64, 32
FOCAL_PX = 32.0


def make_config() -> ModelConfig:
    """2 cameras of 64x32, BEV 10x20 (3 m cells), 10 queries, narrow everything."""
    return dataclasses.replace(
        ModelConfig.tiny(), name="test", image_height=IMAGE_H, image_width=IMAGE_W, bev_cell_m=3.0,
        backbone_widths=(8, 16, 16, 16), backbone_stem_channels=8, norm_groups=4, fpn_channels=16,
        bev_channels=16, bev_heads=2, bev_points_per_level=4, bev_ffn_channels=32, num_queries=10,
        decoder_channels=32, decoder_heads=2, decoder_ffn_channels=64, fusion_heads=2, fusion_max_samples=16)


@pytest.fixture
def config() -> ModelConfig:
    return make_config()


def camera_to_ego(yaw_rad: float, height_m: float = 1.5) -> np.ndarray:
    """A camera looking horizontally along `yaw_rad` (x right, y down, z forward in the camera)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    transform = np.eye(4)
    transform[:3, :3] = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in ego
    transform[:3, 3] = [0.0, 0.0, height_m]
    return transform


def intrinsics(width: int = IMAGE_W, height: int = IMAGE_H, focal: float = FOCAL_PX) -> np.ndarray:
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def image_matrices(count: int = 2) -> torch.Tensor:
    """(count, 4, 4) local -> image for cameras spread evenly in yaw (front first), local = ego."""
    out = []
    for k in range(count):
        K = np.eye(4)
        K[:3, :3] = intrinsics()
        out.append(K @ inverse_se3(camera_to_ego(2.0 * np.pi * k / count)))
    return torch.tensor(np.stack(out), dtype=torch.float32)


# ---- a tiny scene: straight road, 2 cameras, ego driving forward ---------------------------------
WORLD = {  # gt_track_id: (class_id, global polyline)
    0: (1, [(-80.0, 0.0), (200.0, 0.0)]),  # divider
    1: (2, [(-80.0, 6.0), (200.0, 6.0)]),  # boundaries
    2: (2, [(200.0, -6.0), (-80.0, -6.0)]),
    3: (0, [(12.0, -6.0), (16.0, -6.0), (16.0, 6.0), (12.0, 6.0), (12.0, -6.0)]),  # ped crossing
}


@dataclass(frozen=True)
class TinyScene:
    dataroot: Path
    extracted: Path  # folder of <scene>/frames.parquet + gt_instances.parquet
    frames: pa.Table
    gt: pa.Table


def write_tiny_scene(root: Path, num_frames: int = 6, scene_id: str = "tiny-0001") -> TinyScene:
    dataroot = root / "dataroot"
    rng = np.random.default_rng(7)
    cameras = [("CAM_FRONT", 0.0), ("CAM_BACK", np.pi)]
    rows, gt_rows = [], []
    half_x, half_y = 30.0, 15.0
    box = shapely.box(-half_x, -half_y, half_x, half_y)
    for index in range(num_frames):
        local2global = se2_matrix(0.02 * index, 2.5 * index, 0.1 * index)
        camera_records = []
        for name, yaw in cameras:
            cam2ego = camera_to_ego(yaw)
            image = (rng.normal(90, 10, size=(IMAGE_H, IMAGE_W, 3))).clip(0, 255).astype(np.uint8)
            image_SE3_local = np.eye(4)
            image_SE3_local[:3, :3] = intrinsics()
            image_SE3_local = image_SE3_local @ inverse_se3(cam2ego)
            for class_id, polyline in WORLD.values():
                dense = shapely.segmentize(shapely.LineString(polyline), 0.5)
                xy = np.asarray(dense.coords) @ inverse_se3(local2global)[:2, :2].T + inverse_se3(local2global)[:2, 3]
                pts = np.c_[xy, np.zeros(len(xy)), np.ones(len(xy))] @ image_SE3_local.T
                front = pts[:, 2] > 2.0
                uv = (pts[front, :2] / pts[front, 2:3]).round().astype(np.int32)
                if len(uv) > 1:
                    cv2.polylines(image, [uv], False, (240, 240, 240), 1)
            relative = Path("samples") / name / f"{scene_id}_{index:03d}.png"
            (dataroot / relative).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(dataroot / relative), image)
            camera_records.append({"name": name, "image_path": str(relative), "width": IMAGE_W, "height": IMAGE_H,
                                   "intrinsics": intrinsics().ravel().tolist(), "cam2ego": cam2ego.ravel().tolist(),
                                   "timestamp_ns": index * 500_000_000})
        rows.append((index, local2global, camera_records))
        global_SE3 = inverse_se3(local2global)
        for track_id, (class_id, polyline) in WORLD.items():
            xy = np.asarray(polyline) @ global_SE3[:2, :2].T + global_SE3[:2, 3]
            geometry = shapely.LineString(xy)
            clipped = geometry if class_id == 0 and box.contains(geometry) else geometry.intersection(box)
            if clipped.is_empty or clipped.geom_type != "LineString":
                continue
            gt_rows.append((index, class_id, np.asarray(clipped.coords), track_id))
    poses = np.stack([r[1] for r in rows])
    frames = frames_spec.validate(pa.table({
        "dataset": ["nuscenes"] * num_frames, "scene_id": [scene_id] * num_frames,
        "frame_index": pa.array([r[0] for r in rows], type=pa.int32()),
        "timestamp_ns": pa.array([r[0] * 500_000_000 for r in rows], type=pa.int64()),
        "sample_token": [f"tok{r[0]}" for r in rows], "location": ["test"] * num_frames,
        "local2global": poses_to_arrow(poses), "ego2global": poses_to_arrow(poses),
        "cameras": pa.array([r[2] for r in rows], type=pa.list_(frames_spec.CAMERA_TYPE)),
    }).cast(frames_spec.SCHEMA))
    gt = gt_spec.validate(pa.table({
        "dataset": ["nuscenes"] * len(gt_rows), "scene_id": [scene_id] * len(gt_rows),
        "frame_index": pa.array([r[0] for r in gt_rows], type=pa.int32()),
        "class_id": pa.array([r[1] for r in gt_rows], type=pa.int8()),
        "points": points_to_arrow([r[2] for r in gt_rows]),
        "gt_track_id": pa.array([r[3] for r in gt_rows], type=pa.int64()),
    }).cast(gt_spec.SCHEMA))
    extracted = root / "extracted"
    write_table(frames, extracted / scene_id / "frames.parquet")
    write_table(gt, extracted / scene_id / "gt_instances.parquet")
    return TinyScene(dataroot=dataroot, extracted=extracted, frames=frames, gt=gt)


@pytest.fixture
def make_cameras():  # noqa: ANN201 - the factory itself
    """`make_cameras(count)`: (count, 4, 4) local -> image matrices of 64x32 cameras, front first."""
    return image_matrices


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory: pytest.TempPathFactory) -> TinyScene:
    return write_tiny_scene(tmp_path_factory.mktemp("tiny_scene"))
