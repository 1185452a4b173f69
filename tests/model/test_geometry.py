"""Model geometry: ROI normalisation, BEV warp, camera projection, embeddings (values by hand)."""

from __future__ import annotations

import numpy as np
import torch

from histrackmap.geometry.raster import BevGrid
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.model.geometry import (
    bev_position_embedding, denormalize_points, image_SE3_local_matrices, normalize_points, project_points,
    sine_embedding, transform_normalized_points, warp_bev,
)
from histrackmap.types import Roi

ROI = Roi()


def test_normalisation_maps_the_roi_corners_to_the_unit_square() -> None:
    metres = torch.tensor([[-30.0, -15.0], [30.0, 15.0], [0.0, 0.0], [15.0, -7.5]])
    expected = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5], [0.75, 0.25]])
    assert torch.allclose(normalize_points(metres, ROI), expected)
    assert torch.allclose(denormalize_points(expected, ROI), metres)


def test_explicit_propagation_moves_points_by_the_relative_pose() -> None:
    # The ego moved 3 m forward: a point 10 m ahead is now 7 m ahead.
    motion = np.linalg.inv(se2_matrix(0.0, 3.0, 0.0))
    points = normalize_points(torch.tensor([[[10.0, 2.0]]]), ROI)
    moved = denormalize_points(transform_normalized_points(points, motion, ROI), ROI)
    assert torch.allclose(moved, torch.tensor([[[7.0, 2.0]]]), atol=1e-5)
    # A 90 degree turn to the left: a point ahead is now on the right.
    turned = transform_normalized_points(points, np.linalg.inv(se2_matrix(np.pi / 2, 0.0, 0.0)), ROI)
    assert torch.allclose(denormalize_points(turned, ROI), torch.tensor([[[2.0, -10.0]]]), atol=1e-5)


def test_warp_bev_shifts_by_whole_cells() -> None:
    # 3 m cells over 60x30: 10 rows (y) x 20 columns (x). Moving 3 m forward shifts content one column back.
    features = torch.arange(200, dtype=torch.float32).reshape(1, 10, 20)
    motion = np.linalg.inv(se2_matrix(0.0, 3.0, 0.0))
    warped, valid = warp_bev(features, motion, ROI)
    assert torch.allclose(warped[0, :, :-1], features[0, :, 1:])
    assert torch.equal(valid[0, :, :-1], torch.ones(10, 19))
    assert torch.equal(valid[0, :, -1], torch.zeros(10))  # came from outside the old grid
    # and 3 m to the left shifts rows
    warped, _ = warp_bev(features, np.linalg.inv(se2_matrix(0.0, 0.0, 3.0)), ROI)
    assert torch.allclose(warped[0, :-1], features[0, 1:])


def test_projection_of_a_forward_camera() -> None:
    # camera 1.5 m up looking along +x, f = 32 px, 64x32 image
    cam2ego = np.eye(4)
    cam2ego[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    cam2ego[:3, 3] = [0.0, 0.0, 1.5]
    K = np.array([[64.0, 0.0, 64.0], [0.0, 64.0, 32.0], [0.0, 0.0, 1.0]])  # for a 128x64 original
    matrices = image_SE3_local_matrices(K[None], cam2ego[None], np.eye(4), np.eye(4), np.array([[0.5, 0.5]]))
    points = torch.tensor([[10.0, 0.0, 1.5], [10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [10.0, 5.0, 1.5]])
    sample, visible = project_points(points, torch.tensor(matrices, dtype=torch.float32), (32, 64))
    # u = 32 + 32 * X / Z, v = 16 + 32 * Y / Z  (X = -y, Y = 1.5 - z, Z = x)
    assert torch.allclose(sample[0, 0], torch.tensor([0.0, 0.0]), atol=1e-6)
    assert torch.allclose(sample[0, 1], torch.tensor([0.0, (16 + 32 * 0.15) / 16 - 1.0]), atol=1e-6)
    assert torch.allclose(sample[0, 3], torch.tensor([(32 - 16) / 32 - 1.0, 0.0]), atol=1e-6)
    assert visible.tolist() == [[True, True, False, True]]


def test_nuscenes_local_frame_is_offset_from_the_ego() -> None:
    # local frame 1 m ahead of the ego (the LiDAR): a local point at x = 9 is 10 m ahead of the camera
    cam2ego = np.eye(4)
    cam2ego[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    local2global = se2_matrix(0.0, 1.0, 0.0)
    K = np.array([[32.0, 0.0, 32.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]])
    matrix = image_SE3_local_matrices(K[None], cam2ego[None], np.eye(4), local2global, np.ones((1, 2)))[0]
    pixel = matrix @ np.array([9.0, 2.0, 0.0, 1.0])
    assert np.allclose(pixel[:3] / pixel[2], [32 - 32 * 2 / 10, 16, 1.0])


def test_sine_embeddings() -> None:
    embedding = sine_embedding(torch.tensor([[0.0, 0.25]]), 8)
    # per axis 4 channels: sin(2 pi c), sin(2 pi c / 100), cos(...), cos(...)
    expected_y = [np.sin(np.pi / 2), np.sin(np.pi / 2 / 100), np.cos(np.pi / 2), np.cos(np.pi / 2 / 100)]
    assert torch.allclose(embedding[0], torch.tensor([0.0, 0.0, 1.0, 1.0, *expected_y], dtype=torch.float32),
                          atol=1e-6)
    pe = bev_position_embedding(BevGrid(ROI, 3.0), 16)
    assert pe.shape == (16, 10, 20)
    assert not torch.allclose(pe[:, 0, 0], pe[:, 0, 1]) and not torch.allclose(pe[:, 0, 0], pe[:, 1, 0])


def test_a_track_leaving_the_roi_is_cut_to_its_inside_part_and_resampled() -> None:
    """u 0.5, 0.6, ..., 1.2 at v 0.5 (8 points), margin 0.01: inside u <= 0.99 are 0.5 ... 0.9 (5 points,
    arc 0.4) -> 8 points 0.5 + 0.4 k / 7. Wholly inside: unchanged. One point inside: clamped to the box."""
    from histrackmap.model.geometry import resample_inside

    leaving = torch.stack([torch.linspace(0.5, 1.2, 8), torch.full((8,), 0.5)], dim=-1)
    inside = torch.stack([torch.linspace(0.2, 0.4, 8), torch.full((8,), 0.5)], dim=-1)
    gone = torch.stack([torch.linspace(0.95, 1.6, 8), torch.full((8,), 0.5)], dim=-1)
    out = resample_inside(torch.stack([leaving, inside, gone]), 0.01)
    assert torch.allclose(out[0, :, 0], 0.5 + 0.4 * torch.arange(8) / 7, atol=1e-6)
    assert torch.allclose(out[0, :, 1], torch.full((8,), 0.5))
    assert torch.equal(out[1], inside)
    assert torch.allclose(out[2, :, 0], gone[:, 0].clamp(0.01, 0.99))
