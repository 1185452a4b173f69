"""Geometry the network needs, in torch: ROI-normalised points, BEV cells, camera projection,
rigid warps of BEV features and reference points, sinusoidal position embeddings.

Conventions (shared with `histrackmap.geometry.raster.BevGrid`):

- local frame: x forward, y left, metres; the ROI is centred on its origin;
- ROI-normalised points: `u = (x + half_x) / x_extent`, `v = (y + half_y) / y_extent`, both in [0, 1];
- BEV tensors are `(C, H, W)`: rows along y, columns along x, so `grid_sample` coordinates of a
  metric point are simply `(x / half_x, y / half_y)` (align_corners=False, cell centres exact);
- `image_SE3_local` (4x4 per camera): local-frame points to homogeneous pixels of the resized image,
  `K @ inv(cam2ego) @ inv(ego2global) @ local2global` (AV2: local = ego; nuScenes: the local frame
  sits at the LiDAR's x-y with the ego's rotation, docs/data.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor

from histrackmap.geometry.raster import BevGrid
from histrackmap.geometry.se3 import inverse_se3
from histrackmap.types import Roi

DEPTH_EPS_M = 1e-2
"""A projected point counts as in front of a camera when its depth exceeds this."""


# ---- ROI normalisation ------------------------------------------------------------------------------
def normalize_points(points_xy_m: Tensor, roi: Roi) -> Tensor:
    """(..., 2) local metres -> (..., 2) ROI-normalised [0, 1] (inside the ROI)."""
    scale = points_xy_m.new_tensor([roi.x_extent_m, roi.y_extent_m])
    half = points_xy_m.new_tensor([roi.half_x_m, roi.half_y_m])
    return (points_xy_m + half) / scale


def denormalize_points(points_uv: Tensor, roi: Roi) -> Tensor:
    """(..., 2) ROI-normalised -> (..., 2) local metres."""
    scale = points_uv.new_tensor([roi.x_extent_m, roi.y_extent_m])
    half = points_uv.new_tensor([roi.half_x_m, roi.half_y_m])
    return points_uv * scale - half


def bev_cell_centres(grid: BevGrid, *, device: torch.device | None = None) -> Tensor:
    """(H, W, 2) float32 local (x, y) metres of every BEV cell centre."""
    return torch.as_tensor(grid.cell_centres_local(), dtype=torch.float32, device=device)


# ---- rigid motion ---------------------------------------------------------------------------------
def transform_normalized_points(points_uv: Tensor, target_SE3_source: NDArray[np.float64] | Tensor, roi: Roi) -> Tensor:
    """Move ROI-normalised points by the planar part of a rigid 4x4 (explicit track propagation)."""
    motion = torch.as_tensor(target_SE3_source, dtype=points_uv.dtype, device=points_uv.device)
    metres = denormalize_points(points_uv, roi)
    moved = metres @ motion[:2, :2].T + motion[:2, 3]
    return normalize_points(moved, roi)


def resample_inside(points_uv: Tensor, margin: float) -> Tensor:
    """Each (T, N_p, 2) ROI-normalised polyline cut to its points inside `[margin, 1 - margin]` and
    resampled evenly by arc length to N_p points again (issue 25: a track moved by the ego motion keeps
    its points on the part still in the ROI instead of piling them at its edge); a polyline with fewer
    than 2 points inside is clamped to the box instead. Not differentiable (the track state is detached)."""
    from histrackmap.geometry.polyline import resample_polylines

    count, num_points = points_uv.shape[:2]
    out = points_uv.clamp(margin, 1.0 - margin)
    if count == 0:
        return out
    values = points_uv.detach().cpu().numpy().astype(np.float64)
    inside = ((values >= margin) & (values <= 1.0 - margin)).all(axis=-1)  # (T, N_p)
    rows = [k for k in range(count) if 2 <= inside[k].sum() < num_points]
    if rows:
        resampled = resample_polylines([values[k][inside[k]] for k in rows], num_points)
        index = torch.as_tensor(rows, device=points_uv.device)
        out = out.index_copy(0, index, torch.as_tensor(resampled, dtype=points_uv.dtype, device=points_uv.device))
    return out


def warp_bev(features: Tensor, target_SE3_source: NDArray[np.float64] | Tensor, roi: Roi) -> tuple[Tensor, Tensor]:
    """Warp `(C, H, W)` BEV features drawn in the source frame into the target frame (bilinear).

    Returns `(warped (C, H, W), valid (1, H, W))`; valid is the fraction of the bilinear footprint
    that came from inside the source grid (0 where the target cell was outside it).
    """
    _, height, width = features.shape
    motion = torch.as_tensor(target_SE3_source, dtype=torch.float64)
    source_SE3_target = torch.linalg.inv(motion)
    grid = BevGrid(roi, roi.x_extent_m / width)
    centres = bev_cell_centres(grid, device=features.device).to(torch.float64)
    source_xy = centres @ source_SE3_target[:2, :2].T.to(centres) + source_SE3_target[:2, 3].to(centres)
    sample = torch.stack([source_xy[..., 0] / roi.half_x_m, source_xy[..., 1] / roi.half_y_m], dim=-1)
    sample = sample.to(features.dtype)[None]
    stacked = torch.cat([features, features.new_ones(1, height, width)], dim=0)[None]
    warped = F.grid_sample(stacked, sample, mode="bilinear", padding_mode="zeros", align_corners=False)[0]
    return warped[:-1], warped[-1:]


# ---- cameras ----------------------------------------------------------------------------------------
def image_SE3_local_matrices(
    intrinsics: NDArray[np.float64],
    cam2ego: NDArray[np.float64],
    ego2global: NDArray[np.float64],
    local2global: NDArray[np.float64],
    scale_xy: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(N_cam, 4, 4) local -> resized-image homogeneous pixels.

    `intrinsics` (N, 3, 3) of the original images, `cam2ego` (N, 4, 4), `scale_xy` (N, 2) resized /
    original image size per camera.
    """
    count = len(intrinsics)
    K = np.zeros((count, 4, 4))
    K[:, :3, :3] = intrinsics
    K[:, 3, 3] = 1.0
    K[:, 0, :] *= scale_xy[:, 0:1]
    K[:, 1, :] *= scale_xy[:, 1:2]
    ego_SE3_local = inverse_se3(ego2global) @ local2global
    return K @ inverse_se3(cam2ego) @ ego_SE3_local


def project_points(points_xyz: Tensor, image_SE3_local: Tensor, image_hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Project (..., 3) local points into every camera.

    Returns `(sample (N_cam, ..., 2), visible (N_cam, ...))`: grid_sample coordinates in [-1, 1]
    (x along the image width) and whether the point is in front of the camera and inside the image.
    """
    height, width = image_hw
    shape = points_xyz.shape[:-1]
    flat = points_xyz.reshape(-1, 3)
    homogeneous = torch.cat([flat, flat.new_ones(len(flat), 1)], dim=1)
    pixels = torch.einsum("cij,pj->cpi", image_SE3_local.to(flat.dtype), homogeneous)
    depth = pixels[..., 2]
    in_front = depth > DEPTH_EPS_M
    uv = pixels[..., :2] / depth.clamp(min=DEPTH_EPS_M)[..., None]
    sample = torch.stack([uv[..., 0] / width * 2.0 - 1.0, uv[..., 1] / height * 2.0 - 1.0], dim=-1)
    inside = (sample.abs() <= 1.0).all(dim=-1)
    visible = in_front & inside
    # Points behind a camera get a far-away coordinate so that no sampling kernel reaches the image.
    sample = torch.where(visible[..., None], sample, sample.new_full((), -2.0))
    count = image_SE3_local.shape[0]
    return sample.reshape(count, *shape, 2), visible.reshape(count, *shape)


def camera_descriptors(image_SE3_local: Tensor, roi: Roi, image_hw: tuple[int, int]) -> Tensor:
    """(N_cam, 12) ego->image matrices in image-size units (pixel rows / W, H; depth row / half_x).

    The input of the PV camera embedding `PE_cam`; the constant last row is dropped.
    """
    height, width = image_hw
    scale = image_SE3_local.new_tensor([1.0 / width, 1.0 / height, 1.0 / roi.half_x_m, 1.0])
    return (image_SE3_local * scale[None, :, None])[:, :3, :].reshape(len(image_SE3_local), 12)


# ---- position embeddings ----------------------------------------------------------------------
def sine_embedding(coords: Tensor, channels: int, temperature: float = 10000.0) -> Tensor:
    """DETR's sine embedding of (..., D) coordinates in [0, 1]: (..., channels), channels / D per axis."""
    dims = coords.shape[-1]
    per_axis = channels // dims
    if per_axis % 2 or per_axis * dims != channels:
        raise ValueError(f"sine_embedding: {channels} channels do not split into {dims} even parts")
    index = torch.arange(per_axis // 2, dtype=coords.dtype, device=coords.device)
    frequencies = temperature ** (2.0 * index / per_axis)
    angles = coords[..., None] * (2.0 * math.pi) / frequencies  # (..., D, per_axis / 2)
    embedding = torch.cat([angles.sin(), angles.cos()], dim=-1)  # (..., D, per_axis)
    return embedding.flatten(-2)


def bev_position_embedding(grid: BevGrid, channels: int, *, device: torch.device | None = None) -> Tensor:
    """(channels, H, W) sinusoidal embedding of each cell's ROI-normalised (x, y): PE_bev."""
    centres = normalize_points(bev_cell_centres(grid, device=device), grid.roi)
    return sine_embedding(centres, channels).permute(2, 0, 1).contiguous()


def inverse_sigmoid(x: Tensor, eps: float = 1e-4) -> Tensor:
    x = x.clamp(eps, 1.0 - eps)
    return torch.log(x / (1.0 - x))
