"""Divider steps: root-to-leaf path order (against networkx), lane-side rules, end joining, boundary drop."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import box

from histrackmap.datasets.av2_dividers import LaneGraph, LaneRecord, root_to_leaf_paths
from histrackmap.datasets.av2_map import drop_boundary_dividers, join_ends


def node(i: int) -> tuple[float, float, float]:
    return (float(i), float(i * i % 7), 0.5)


def edges_xyz(edge_list: list[tuple[int, int]]) -> np.ndarray:
    return np.asarray([[node(u), node(v)] for u, v in edge_list], dtype=np.float64)


def paths_as_nodes(edge_list: list[tuple[int, int]]) -> list[list[int]]:
    xyz, paths = root_to_leaf_paths(edges_xyz(edge_list))
    label = {tuple(node(i)): i for i in range(100)}
    return [[label[tuple(xyz[n])] for n in p] for p in paths]


def test_paths_of_a_fork_and_a_merge_by_hand():
    # 0 -> 1 -> 2 -> {3 -> 4, 5}; 6 -> 2 ; edge (1, 2) given twice counts once
    edge_list = [(0, 1), (1, 2), (2, 3), (3, 4), (2, 5), (6, 2), (1, 2)]
    # roots in insertion order: 0, 6; leaves in insertion order: 4, 5
    assert paths_as_nodes(edge_list) == [[0, 1, 2, 3, 4], [0, 1, 2, 5], [6, 2, 3, 4], [6, 2, 5]]


def test_cycles_and_self_loops():
    # 0 -> 1 -> 2 -> 1 (cycle), 2 -> 3; 4 -> 4 self loop then 4 -> 5 (4 has in-degree 1: no root)
    assert paths_as_nodes([(0, 1), (1, 2), (2, 1), (2, 3), (4, 4), (4, 5)]) == [[0, 1, 2, 3]]


def test_path_order_matches_networkx_on_random_graphs():
    nx = pytest.importorskip("networkx")
    rng = np.random.default_rng(7)
    for trial in range(60):
        n = int(rng.integers(3, 14))
        m = int(rng.integers(n - 1, 2 * n + 2))
        edge_list = [(int(rng.integers(n)), int(rng.integers(n))) for _ in range(m)]
        graph = nx.DiGraph()
        for u, v in edge_list:
            graph.add_edge(u, v)
        roots = [v for v, d in graph.in_degree() if d == 0]
        leaves = [v for v, d in graph.out_degree() if d == 0]
        expected = [p for r in roots for leaf in leaves for p in nx.all_simple_paths(graph, r, leaf)]
        assert paths_as_nodes(edge_list) == expected, f"trial {trial}: {edge_list}"


def lane(lane_id: int, y_left: float, y_right: float, x0: float, x1: float, *, left=None, right=None,
         preds=(), succs=(), intersection=False) -> LaneRecord:
    xs = np.linspace(x0, x1, 5)
    return LaneRecord(lane_id, intersection, left, right, tuple(preds), tuple(succs),
                      np.stack([xs, np.full(5, y_left), np.zeros(5)], axis=1),
                      np.stack([xs, np.full(5, y_right), np.zeros(5)], axis=1))


def test_shared_boundary_is_taken_once_and_chained_along_successors():
    # two parallel lanes (ids 1 | 2, 1 on the left of 2), each continued by a successor (3 | 4)
    lanes = [
        lane(1, 3.5, 0.0, 0, 10, right=2, succs=[3]),
        lane(2, 0.0, -3.5, 0, 10, left=1, succs=[4]),
        lane(3, 3.5, 0.0, 10, 20, right=4, preds=[1]),
        lane(4, 0.0, -3.5, 10, 20, left=3, preds=[2]),
        lane(5, 7.0, 3.5, 0, 20, intersection=True, right=1),
    ]
    graph = LaneGraph(lanes)
    paths = graph.paths(box(-1, -10, 21, 10))
    # lane 2's left boundary (y = 0) is dropped as the double of lane 1's right one; 1 -> 3 chain
    assert len(paths) == 1
    (path,) = paths
    assert path[0].tolist() == [0.0, 0.0, 0.0] and path[-1].tolist() == [20.0, 0.0, 0.0]
    assert len(path) == 2  # simplify(0.2) of a straight chain keeps the two ends
    # a patch touching only lanes 3 and 4 gives the second half alone
    (half,) = graph.paths(box(12, -10, 21, 10))
    assert half[0].tolist() == [10.0, 0.0, 0.0] and half[-1].tolist() == [20.0, 0.0, 0.0]


def test_join_ends_all_four_cases_and_no_join():
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    assert [j.tolist() for j in join_ends([a, np.array([[1.05, 0, 0], [2, 0, 0]])])] == \
        [[[0, 0, 0], [1, 0, 0], [1.05, 0, 0], [2, 0, 0]]]  # end-begin
    assert join_ends([a, np.array([[2.0, 0, 0], [1.05, 0, 0]])])[0][-1].tolist() == [2, 0, 0]  # end-end
    assert join_ends([a, np.array([[-1.0, 0, 0], [0.05, 0, 0]])])[0][0].tolist() == [-1, 0, 0]  # begin-end
    assert join_ends([a, np.array([[0.05, 0, 0], [-1.0, 0, 0]])])[0][0].tolist() == [-1, 0, 0]  # begin-begin
    far = np.array([[5.0, 0, 0], [6, 0, 0]])
    assert len(join_ends([a, far])) == 2
    # chains: three pieces end to end become one line
    assert len(join_ends([a, np.array([[2.0, 0, 0], [3, 0, 0]]), np.array([[1.0, 0, 0], [2, 0, 0]])])) == 1


def test_divider_on_a_boundary_is_dropped():
    boundary = shapely.linestrings([[0.0, 5.0], [20.0, 5.0]])
    on = np.array([[0.0, 5.1, 0.0], [20.0, 5.1, 0.0]])  # 0.1 m off: buffers overlap 0.5 m wide
    off = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    crossing = np.array([[10.0, -5.0, 0.0], [10.0, 10.0, 0.0]])  # overlap 0.36 m² < 0.2 * 15
    kept = drop_boundary_dividers([on, off, crossing], [boundary])
    assert [k.tolist() for k in kept] == [off.tolist(), crossing.tolist()]
