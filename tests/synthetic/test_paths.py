"""Reference paths: exact lines and arcs, continuous headings, exact offsets."""

from __future__ import annotations

import numpy as np
import pytest

from histrackmap.synthetic.paths import arc_path, bezier_points, filleted_path


def test_fillet_is_tangent_continuous_and_ends_at_the_last_waypoint():
    path = filleted_path(np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0]]), np.array([30.0]))
    # a 90 degree corner rounded by R = 30: two lines of 70 m and a quarter circle
    assert path.length == pytest.approx(70 + 70 + 30 * np.pi / 2)
    s = np.linspace(0.0, path.length, 4001)
    points, tangents = path.evaluate(s)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    assert np.allclose(steps, path.length / 4000, rtol=1e-6)  # unit speed everywhere, no jumps
    assert np.allclose(points[-1], [100.0, 100.0])
    assert np.allclose(tangents[0], [1, 0]) and np.allclose(tangents[-1], [0, 1])
    assert path.curvature_at(np.array([80.0]))[0] == pytest.approx(1 / 30)


def test_offsets_of_an_arc_are_concentric_arcs():
    path = arc_path(np.array([5.0, -2.0]), 20.0, 0.3, 1.2)
    s = path.stations(0.0, path.length)
    for offset in (-3.5, 0.0, 4.0):
        points = path.offset_points(s, np.full_like(s, offset))
        assert np.allclose(np.linalg.norm(points - [5.0, -2.0], axis=1), 20.0 - offset)  # left = towards the centre
    assert np.max(np.diff(s)) <= 1.0 + 1e-9 and s[0] == 0 and s[-1] == path.length


def test_stations_keep_breaks_and_lines_need_only_their_ends():
    path = filleted_path(np.array([[0.0, 0.0], [50.0, 0.0]]), np.zeros(0))
    assert np.allclose(path.stations(0.0, 50.0, np.array([12.5])), [0.0, 12.5, 50.0])


def test_bezier_matches_end_points_and_headings():
    points, tangents = bezier_points(np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([10.0, 10.0]), np.array([0.0, 1.0]))
    assert np.allclose(points[0], [0, 0]) and np.allclose(points[-1], [10, 10])
    assert np.allclose(tangents[0], [1, 0]) and np.allclose(tangents[-1], [0, 1])
    # close to a quarter circle of radius 10 about (0, 10)
    assert np.abs(np.linalg.norm(points - [0.0, 10.0], axis=1) - 10.0).max() < 0.05


def test_bad_paths():
    with pytest.raises(ValueError, match="too large"):
        filleted_path(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), np.array([30.0]))
    with pytest.raises(ValueError, match="repeated"):
        filleted_path(np.array([[0.0, 0.0], [0.0, 0.0]]), np.zeros(0))
    with pytest.raises(ValueError, match="radii"):
        filleted_path(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), np.zeros(0))
