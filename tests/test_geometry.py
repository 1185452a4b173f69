import numpy as np
import pytest

from histrackmap.geometry.polyline import resample_polyline, resample_polylines
from histrackmap.geometry.se3 import inverse_se3, se2_matrix, transform_points_2d


def test_resample_l_shape_by_arc_length():
    # (0,0)->(2,0)->(2,2): length 4; 5 points at arc 0,1,2,3,4
    out = resample_polyline(np.array([[0.0, 0], [2, 0], [2, 2]]), 5)
    np.testing.assert_allclose(out, [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]], atol=1e-12)


def test_resample_batch_matches_single_and_handles_degenerate():
    lines = [np.array([[0.0, 0], [3, 4]]), np.array([[1.0, 1], [1, 1]]), np.array([[0.0, 0], [1, 0], [1, 5]])]
    batch = resample_polylines(lines, 7)
    for line, got in zip(lines, batch):
        np.testing.assert_allclose(got, resample_polyline(line, 7))
    np.testing.assert_allclose(batch[0][3], [1.5, 2.0])
    np.testing.assert_allclose(batch[1], np.ones((7, 2)))
    np.testing.assert_allclose(batch[2][-1], [1, 5])


def test_resample_rejects_too_few_targets():
    with pytest.raises(ValueError, match="num_points"):
        resample_polyline(np.zeros((2, 2)), 1)


def test_se2_inverse_roundtrip():
    pose = se2_matrix(np.pi / 2, 10.0, -3.0)
    pts = np.array([[1.0, 0.0], [0.0, 2.0]])
    moved = transform_points_2d(pose, pts)
    np.testing.assert_allclose(moved, [[10.0, -2.0], [8.0, -3.0]], atol=1e-12)
    np.testing.assert_allclose(transform_points_2d(inverse_se3(pose), moved), pts, atol=1e-12)
