"""Rigid transforms stored as row-major 4x4 float64 arrays.

Names carry the frames: `global_SE3_local` maps local-frame points into the global frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from histrackmap.geometry import exact

FloatArray = NDArray[np.float64]


def make_se3(rotation: FloatArray, translation: FloatArray) -> FloatArray:
    """4x4 transform from a 3x3 rotation and a 3-vector translation."""
    transform = np.eye(4)
    transform[:3, :3] = np.asarray(rotation, dtype=np.float64)
    transform[:3, 3] = np.asarray(translation, dtype=np.float64)
    return transform


def inverse_se3(transform: FloatArray) -> FloatArray:
    """Exact inverse of a rigid 4x4 transform (or a stack of them, shape (..., 4, 4))."""
    transform = np.asarray(transform, dtype=np.float64)
    rotation_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    inverse = np.zeros_like(transform)
    inverse[..., :3, :3] = rotation_t
    inverse[..., :3, 3] = -exact.matmul(rotation_t, transform[..., :3, 3, None])[..., 0]
    inverse[..., 3, 3] = 1.0
    return inverse


def transform_points_2d(target_SE3_source: FloatArray, points_xy: FloatArray, z: float = 0.0) -> FloatArray:
    """Move (..., 2) points (taken at height `z`) by a 4x4 transform; returns (..., 2) (z dropped)."""
    points_xy = np.asarray(points_xy, dtype=np.float64)
    rotation = target_SE3_source[:3, :3]
    out = exact.rotate(points_xy, rotation[:2, :2]) + z * rotation[:2, 2] + target_SE3_source[:2, 3]
    return out


def transform_points_3d(target_SE3_source: FloatArray, points_xyz: FloatArray) -> FloatArray:
    """Move (N, 3) points by a 4x4 transform."""
    points_xyz = np.asarray(points_xyz, dtype=np.float64)
    return exact.rotate(points_xyz, target_SE3_source[:3, :3]) + target_SE3_source[:3, 3]


def yaw_of(transform: FloatArray) -> float:
    """Heading (rad) of the transform's x axis in the target's x-y plane."""
    return float(np.arctan2(transform[1, 0], transform[0, 0]))


def se2_matrix(yaw_rad: float, tx_m: float, ty_m: float) -> FloatArray:
    """4x4 transform of a planar rotation by `yaw_rad` then translation (tx, ty)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return make_se3(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([tx_m, ty_m, 0.0]))


def planar_pose_noise(rng: np.random.Generator, sigma_t_m: float, sigma_r_rad: float) -> FloatArray:
    """A random planar perturbation for robustness studies (paper Sec. 4.4): Gaussian x, y translation
    (`sigma_t_m` per axis) and yaw (`sigma_r_rad`). Compose with a motion as `motion @ noise`."""
    dx, dy = rng.normal(0.0, 1.0, size=2) * sigma_t_m
    dyaw = rng.normal(0.0, 1.0) * sigma_r_rad
    return se2_matrix(float(dyaw), float(dx), float(dy))
