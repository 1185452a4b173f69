"""`histrackmap.geometry.exact`: numpy's results to the last bits of a left-to-right sum, and the same bits
under every OpenBLAS kernel (numpy's `@` on the same numbers is not)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from histrackmap.geometry import exact

REPO_ROOT = Path(__file__).resolve().parents[2]


def _left_to_right(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    """a @ b in Python floats: each element a[i][0]*b[0][j] + a[i][1]*b[1][j] + ..., added in order."""
    out = []
    for row in a:
        out_row = []
        for j in range(len(b[0])):
            total = row[0] * b[0][j]
            for k in range(1, len(b)):
                total = total + row[k] * b[k][j]
            out_row.append(total)
        out.append(out_row)
    return out


def test_matmul_is_the_left_to_right_sum_bit_for_bit_and_numpys_product_to_rounding() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(5, 3)) * 1e3, rng.normal(size=(3, 4))
    got = exact.matmul(a, b)
    assert got.tolist() == _left_to_right(a.tolist(), b.tolist())
    np.testing.assert_allclose(got, a @ b, rtol=1e-13)
    stack = rng.normal(size=(2, 4, 4))
    np.testing.assert_allclose(exact.matmul(stack, stack), stack @ stack, rtol=1e-13)
    v = rng.normal(size=3)
    np.testing.assert_allclose(exact.matmul(a[:3], v), a[:3] @ v, rtol=1e-13)
    np.testing.assert_allclose(exact.matmul(v, b), v @ b, rtol=1e-13)
    assert exact.matmul(a[:3], v).shape == (3,) and exact.matmul(v, b).shape == (4,)
    with pytest.raises(ValueError, match="do not chain"):
        exact.matmul(a, a)


def test_dot_norm_rotate_transform_solve_by_hand() -> None:
    assert float(exact.dot([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])) == 32.0
    assert float(exact.norm([3.0, 4.0])) == 5.0
    np.testing.assert_array_equal(exact.norm(np.array([[3.0, 4.0], [5.0, 12.0]])), [5.0, 13.0])
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # +90 degrees about z
    np.testing.assert_array_equal(exact.rotate(np.array([[1.0, 2.0, 3.0]]), quarter), [[-2.0, 1.0, 3.0]])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = quarter, (10.0, 20.0, 0.5)
    np.testing.assert_array_equal(exact.transform(pose, np.array([[1.0, 0.0, 0.0]])), [[10.0, 21.0, 0.5]])
    assert exact.solve_2x2([[2.0, 1.0], [1.0, 3.0]], [3.0, 5.0]) == pytest.approx((0.8, 1.4), abs=1e-15)
    assert exact.det_2x2([[2.0, 1.0], [1.0, 3.0]]) == 5.0
    with pytest.raises(ValueError, match="singular"):
        exact.solve_2x2([[1.0, 2.0], [2.0, 4.0]], [1.0, 1.0])


def test_quaternion_matrix_is_pyquaternions_rotation_matrix() -> None:
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(50, 4)):
        q = q / np.sqrt(float(exact.dot(q, q)))
        np.testing.assert_allclose(exact.quaternion_matrix(q), Quaternion(q).rotation_matrix, atol=2e-16)
    yaw = np.pi / 3  # a yaw about z: cos / sin in the top-left block, by hand
    matrix = exact.quaternion_matrix([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    np.testing.assert_allclose(matrix, [[0.5, -np.sqrt(3) / 2, 0], [np.sqrt(3) / 2, 0.5, 0], [0, 0, 1]], atol=1e-15)
    # pyquaternion's normalisation: left alone within 1e-14 of unit, divided by the norm otherwise
    np.testing.assert_array_equal(exact.unit_quaternion([2.0, 0.0, 0.0, 0.0]), [1.0, 0.0, 0.0, 0.0])
    nearly = np.array([1.0 + 2e-15, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(exact.unit_quaternion(nearly), nearly)


def test_fma_rounds_once() -> None:
    # 1 + 2^-52 squared is 1 + 2^-51 + 2^-104: a plain multiply rounds the 2^-104 away, the FMA keeps it
    x = 1.0 + 2.0**-52
    assert x * x - (1.0 + 2.0**-51) == 0.0
    assert exact.fma(x, x, -(1.0 + 2.0**-51)) == 2.0**-104
    assert exact.fma(3.0, 4.0, 5.0) == 17.0
    np.testing.assert_array_equal(exact.matmul_fma([[1.0, 2.0], [3.0, 4.0]], [5.0, 6.0]), [17.0, 39.0])
    with pytest.raises(ValueError, match="small transforms"):
        exact.matmul_fma(np.ones((100, 50)), np.ones((50, 3)))


_PROBE = """
import hashlib, json, numpy as np
from histrackmap.geometry import exact, se3
rng = np.random.default_rng(7)
q = rng.normal(size=(200, 4)); points = rng.normal(size=(500, 3)) * 300.0
poses = np.stack([se3.make_se3(exact.quaternion_matrix(v), v[:3] * 100.0) for v in q])
ours = [exact.matmul(poses[:-1], poses[1:]), se3.inverse_se3(poses), se3.transform_points_3d(poses[3], points),
        exact.norm(points), np.array([exact.quaternion_matrix(v) for v in q]),
        np.array([exact.matmul_fma(a, b) for a, b in zip(poses[:40], poses[1:41])])]
blas = [poses[:-1] @ poses[1:], points @ poses[3][:3, :3].T]
fma = np.array_equal(np.array([exact.matmul_fma(a, b) for a, b in zip(poses[:40], poses[1:41])]),
                     poses[:40] @ poses[1:41])
digest = lambda arrays: hashlib.sha256(b"".join(np.ascontiguousarray(x).tobytes() for x in arrays)).hexdigest()
print(json.dumps({"exact": digest(ours), "blas": digest(blas), "fma_is_blas": fma}))
"""


def _probe(coretype: str) -> dict[str, str]:
    env = {**os.environ, "OPENBLAS_CORETYPE": coretype,
           "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def _cpu_has(core: str) -> bool:
    flags = {"Prescott": {"pni"}, "Sandybridge": {"avx"}, "Haswell": {"fma", "avx2"}, "SkylakeX": {"avx512f"}}[core]
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return flags <= set(next((line.split(":", 1)[1].split() for line in text.splitlines()
                              if line.startswith("flags")), []))


def test_the_same_bits_under_every_openblas_kernel() -> None:
    """Each kernel numpy's OpenBLAS offers on x86-64 that this CPU can execute:
    `exact` gives one digest; numpy's `@` gives another per kernel where this CPU runs more than one."""
    # only the kernels this CPU can execute: OpenBLAS runs a forced kernel as asked, so SkylakeX's
    # AVX-512 code on a CPU without it dies of SIGILL (seen on an AMD EPYC without avx512f)
    runnable = [core for core in ("Prescott", "Sandybridge", "Haswell", "SkylakeX") if _cpu_has(core)]
    results = {core: _probe(core) for core in runnable}
    assert len({r["exact"] for r in results.values()}) == 1, results
    # the FMA kernels' bits: what numpy's `@` gives under Haswell and SkylakeX (where this CPU runs them)
    assert all(results[core]["fma_is_blas"] for core in ("Haswell", "SkylakeX") if core in results), results
    if "Sandybridge" in results:
        assert not results["Sandybridge"]["fma_is_blas"]
    blas = {r["blas"] for r in results.values()}
    if len(blas) == 1:
        pytest.skip("this CPU runs only one of these OpenBLAS kernels: the exact digests cannot differ here")
