"""Small-transform arithmetic whose bits do not depend on the CPU: no BLAS, a fixed order of operations.

numpy hands `@`, `np.dot`, a 1-D `np.linalg.norm` and `np.linalg.solve` to OpenBLAS, which picks
its kernels for the CPU at run time (Prescott, Sandybridge, Haswell, SkylakeX, Zen, ...). The
kernels sum in other orders and some fuse multiply-adds, so the same 3x3 rotation applied to the
same point ends in another last bit on another machine (or with `OPENBLAS_CORETYPE` set). The
data this project writes and hashes (the demo datasets, the extracted poses and map elements,
hence the training-data fingerprint of the shipped networks) goes through these functions
instead: every output element is `a[0]*b[0] + a[1]*b[1] + ...`, added left to right as reference
BLAS does, each step one IEEE-754 multiply or add (numpy never fuses them), so every x86-64
machine gets the same bits.

pyquaternion (used by the nuScenes devkit and MapTracker's converter) computes its rotation
matrix, its norm and its unit test with `np.dot`. Where our extraction must take MapTracker's
decisions at the ROI corners (the nuScenes poses and patch angle), `quaternion_matrix`,
`unit_quaternion` and `matmul_fma` compute what OpenBLAS's FMA kernels (Haswell, SkylakeX,
Cooperlake, Zen: every x86-64 CPU since 2013) compute for these small products,
`acc = fma(a[k], b[k], acc)` for k ascending (bit for bit on 3,000 random 4x4 products under each),
with an exact FMA (`fma`), so a CPU without FMA gets those bits too.

Not covered (see README "Which bits are reproducible where"): numpy's float64 sin, cos, arctan2, exp
on arrays, which numpy dispatches to other code on CPUs with AVX-512 (`NPY_DISABLE_CPU_FEATURES`),
and libm's functions, which glibc picks per CPU too.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_UNIT_TOLERANCE = 1e-14  # pyquaternion's `is_unit` default


def matmul(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """`a @ b` (float64; 1-D operands as numpy treats them, stacks broadcast), summed over the shared
    axis left to right."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    vector_a, vector_b = a.ndim == 1, b.ndim == 1
    a = a[None, :] if vector_a else a
    b = b[:, None] if vector_b else b
    if a.shape[-1] != b.shape[-2] or a.shape[-1] == 0:
        raise ValueError(f"matmul: shapes {a.shape} and {b.shape} do not chain")
    out = a[..., :, 0, None] * b[..., 0, None, :]
    for k in range(1, a.shape[-1]):  # the shared axis: 2 to 4 long here, never the points
        out = out + a[..., :, k, None] * b[..., k, None, :]
    out = out[..., 0] if vector_b else out
    return out[..., 0, :] if vector_a else out


def dot(u: ArrayLike, v: ArrayLike) -> FloatArray:
    """Sum of `u * v` over the last axis, left to right (shape: the broadcast leading axes)."""
    product = np.asarray(u, dtype=np.float64) * np.asarray(v, dtype=np.float64)
    out = product[..., 0]
    for k in range(1, product.shape[-1]):
        out = out + product[..., k]
    return out


def norm(v: ArrayLike) -> FloatArray:
    """Euclidean norm over the last axis (`sqrt(dot(v, v))`; sqrt is exact-rounded everywhere)."""
    return np.sqrt(dot(v, v))


def rotate(points: ArrayLike, rotation: ArrayLike) -> FloatArray:
    """(..., n) points turned by an n x n `rotation`: `points @ rotation.T`."""
    return matmul(points, np.swapaxes(np.asarray(rotation, dtype=np.float64), -1, -2))


def transform(target_SE3_source: ArrayLike, points: ArrayLike) -> FloatArray:
    """(N, 3) points moved by a 4x4 transform: `points @ R.T + t`."""
    transform_ = np.asarray(target_SE3_source, dtype=np.float64)
    return rotate(points, transform_[:3, :3]) + transform_[:3, 3]


def solve_2x2(matrix: ArrayLike, rhs: ArrayLike) -> tuple[float, float]:
    """x with `matrix @ x = rhs` by Cramer's rule (the caller refuses near-singular matrices)."""
    (a, b), (c, d) = np.asarray(matrix, dtype=np.float64).tolist()
    e, f = np.asarray(rhs, dtype=np.float64).tolist()
    det = det_2x2(matrix)
    if det == 0.0:
        raise ValueError("solve_2x2: the matrix is singular")
    return (e * d - b * f) / det, (a * f - e * c) / det


def det_2x2(matrix: ArrayLike) -> float:
    (a, b), (c, d) = np.asarray(matrix, dtype=np.float64).tolist()
    return a * d - b * c


def fma(a: float, b: float, c: float) -> float:
    """`a * b + c` rounded once, as the FMA instruction computes it, on any CPU (exact rational
    arithmetic; its conversion to float rounds to nearest even). Finite inputs only."""
    return float(Fraction(a) * Fraction(b) + Fraction(c))


_FMA_MAX_PRODUCTS = 4096  # matmul_fma is for 4x4 transforms, not for point clouds


def matmul_fma(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """`a @ b` of small 1-D / 2-D operands as OpenBLAS's FMA kernels sum it: `acc = fma(a_ik, b_kj, acc)`
    for k ascending, from 0."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    vector_a, vector_b = a.ndim == 1, b.ndim == 1
    rows = a.reshape(1, -1) if vector_a else a
    cols = b.reshape(-1, 1) if vector_b else b
    if rows.ndim != 2 or cols.ndim != 2 or rows.shape[1] != cols.shape[0]:
        raise ValueError(f"matmul_fma: shapes {a.shape} and {b.shape} do not chain")
    if rows.size * cols.shape[1] > _FMA_MAX_PRODUCTS:
        raise ValueError(f"matmul_fma is for small transforms, got {a.shape} @ {b.shape}")
    left, right = rows.tolist(), cols.T.tolist()
    out = np.empty((len(left), len(right)))
    for i, row in enumerate(left):
        for j, col in enumerate(right):
            acc = 0.0
            for x, y in zip(row, col):
                acc = fma(x, y, acc)
            out[i, j] = acc
    out = out[:, 0] if vector_b else out
    return out[0] if vector_a else out


def unit_quaternion(q_wxyz: ArrayLike) -> FloatArray:
    """pyquaternion's `_normalise`: divided by its norm unless |q|^2 is within 1e-14 of 1 (|q|^2 as
    the FMA kernels' `np.dot` sums it)."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(4)
    squares = float(matmul_fma(q, q))
    if abs(1.0 - squares) < _UNIT_TOLERANCE:
        return q.copy()
    return q / math.sqrt(squares) if squares > 0 else q.copy()


def quaternion_matrix(q_wxyz: ArrayLike) -> FloatArray:
    """3x3 rotation of a (w, x, y, z) quaternion: pyquaternion's `rotation_matrix` (normalised first,
    then `Q @ conj(Qbar).T`, its lower-right 3x3), with the FMA kernels' bits."""
    w, x, y, z = unit_quaternion(q_wxyz).tolist()
    q_matrix = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
    q_bar_matrix = np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])
    return matmul_fma(q_matrix, q_bar_matrix.T)[1:, 1:]


__all__ = ["det_2x2", "dot", "fma", "matmul", "matmul_fma", "norm", "quaternion_matrix", "rotate", "solve_2x2", "transform",
           "unit_quaternion"]
