"""The road network's topology: a jittered grid graph, junctions, and roads between them.

A road runs from one junction to another through any degree-2 nodes (bends). Each road gets
its lane layout here; its geometry is built in `roads.py`, the junctions' in `junctions.py`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from histrackmap.geometry import exact
from histrackmap.synthetic.config import WorldConfig
from histrackmap.synthetic.elements import MarkType


@dataclass(frozen=True)
class LaneLayout:
    """Lanes of one road. `fwd` lanes run from junction a to b, on the right of that direction."""

    n_fwd: int
    n_bwd: int
    lane_width_m: float
    median_m: float  # 0: the directions meet at a painted centre line
    center_mark: MarkType
    lane_drop: bool  # the outermost fwd lane ends part-way along the road

    def half_width_m(self, side: str, at_end: str) -> float:
        """Half width on the `side` ('fwd' = right of a->b, 'bwd' = left) at road end 'a' or 'b'."""
        lanes = self.n_fwd if side == "fwd" else self.n_bwd
        if side == "fwd" and self.lane_drop and at_end == "b":
            lanes -= 1
        return self.median_m / 2.0 + lanes * self.lane_width_m


@dataclass(frozen=True, eq=False)
class RoadSpec:
    id: int
    node_a: int
    node_b: int
    waypoints: np.ndarray  # (K, 2): node a, bends and curve points, node b
    bend_flags: tuple[bool, ...]  # per interior waypoint: a grid corner (True) or a curve point
    lanes: LaneLayout


@dataclass(frozen=True, eq=False)
class Layout:
    node_xy: np.ndarray  # (N, 2)
    junctions: tuple[int, ...]  # node ids of degree >= 3
    roundabouts: frozenset[int]
    roads: tuple[RoadSpec, ...]


def _grid(config: WorldConfig, rng: np.random.Generator) -> tuple[np.ndarray, set[tuple[int, int]], int, int]:
    cols, rows = config.grid_shape
    low, high = config.block_size_m
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(low, high, cols - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(low, high, rows - 1))])
    gx, gy = np.meshgrid(xs, ys, indexing="xy")  # node id = row * cols + col
    node_xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    node_xy += rng.uniform(-config.node_jitter_m, config.node_jitter_m, node_xy.shape)
    node_xy += np.asarray(config.origin_m)
    edges: set[tuple[int, int]] = set()
    for r in range(rows):
        for c in range(cols):
            n = r * cols + c
            if c + 1 < cols:
                edges.add((n, n + 1))
            if r + 1 < rows:
                edges.add((n, n + cols))
    return node_xy, edges, cols, rows


def _connected(n_nodes: int, edges: set[tuple[int, int]]) -> bool:
    adjacency: dict[int, list[int]] = {n: [] for n in range(n_nodes)}
    for a, b in edges:
        adjacency[a].append(b)
        adjacency[b].append(a)
    seen, queue = {0}, deque([0])
    while queue:
        for m in adjacency[queue.popleft()]:
            if m not in seen:
                seen.add(m)
                queue.append(m)
    return len(seen) == n_nodes


def _degrees(n_nodes: int, edges: set[tuple[int, int]]) -> np.ndarray:
    degree = np.zeros(n_nodes, dtype=int)
    for a, b in edges:
        degree[a] += 1
        degree[b] += 1
    return degree


def _lane_layout(config: WorldConfig, rng: np.random.Generator) -> LaneLayout:
    low, high = config.lanes_per_direction
    n_fwd = int(rng.integers(low, high + 1))
    n_bwd = n_fwd if rng.random() < 0.6 else int(rng.integers(low, high + 1))
    width = float(np.round(rng.uniform(*config.lane_width_m), 2))
    median = float(np.round(rng.uniform(2.0, 4.0), 1)) if (n_fwd + n_bwd >= 3 and rng.random() < config.p_median) else 0.0
    if median > 0:
        center = MarkType.NONE
    elif n_fwd + n_bwd >= 4:
        center = MarkType.DOUBLE_SOLID_YELLOW
    else:
        center = [MarkType.DOUBLE_SOLID_YELLOW, MarkType.SOLID_YELLOW, MarkType.DASHED_YELLOW][int(rng.integers(0, 3))]
    lane_drop = n_fwd >= 2 and rng.random() < config.p_lane_drop
    return LaneLayout(n_fwd, n_bwd, width, median, center, lane_drop)


def _chains(n_nodes: int, edges: set[tuple[int, int]], degree: np.ndarray) -> list[list[int]]:
    """Node sequences junction -> (bends) -> junction covering every edge once."""
    adjacency: dict[int, list[int]] = {n: [] for n in range(n_nodes)}
    for a, b in sorted(edges):
        adjacency[a].append(b)
        adjacency[b].append(a)
    used: set[tuple[int, int]] = set()
    chains = []
    for start in range(n_nodes):
        if degree[start] < 3:
            continue
        for nxt in adjacency[start]:
            if (min(start, nxt), max(start, nxt)) in used:
                continue
            chain, prev, cur = [start], start, nxt
            used.add((min(prev, cur), max(prev, cur)))
            while degree[cur] == 2:
                chain.append(cur)
                following = [m for m in adjacency[cur] if m != prev][0]
                prev, cur = cur, following
                used.add((min(prev, cur), max(prev, cur)))
            chain.append(cur)
            chains.append(chain)
    return chains


def make_layout(config: WorldConfig, rng: np.random.Generator) -> Layout:
    node_xy, edges, cols, rows = _grid(config, rng)
    n_nodes = len(node_xy)
    ordered = sorted(edges)
    for index in rng.permutation(len(ordered)):
        edge = ordered[int(index)]
        if rng.random() >= config.p_remove_edge:
            continue
        degree = _degrees(n_nodes, edges)
        if degree[edge[0]] < 4 or degree[edge[1]] < 4:
            continue
        trial = edges - {edge}
        if _connected(n_nodes, trial):
            edges = trial
    degree = _degrees(n_nodes, edges)
    interior = [r * cols + c for r in range(1, rows - 1) for c in range(1, cols - 1) if degree[r * cols + c] == 4]
    if len(interior) < config.n_roundabouts:
        interior = [r * cols + c for r in range(1, rows - 1) for c in range(1, cols - 1) if degree[r * cols + c] >= 3]
    picks = rng.permutation(len(interior))[: config.n_roundabouts]
    roundabouts = frozenset(int(interior[i]) for i in picks)

    roads = []
    for road_id, chain in enumerate(_chains(n_nodes, edges, degree)):
        lanes = _lane_layout(config, rng)
        points = [node_xy[chain[0]]]
        flags: list[bool] = []
        for i in range(1, len(chain)):
            a, b = node_xy[chain[i - 1]], node_xy[chain[i]]
            if rng.random() < config.p_curved_road:
                length = float(exact.norm(b - a))
                normal = np.array([a[1] - b[1], b[0] - a[0]]) / length
                offset = rng.choice([-1.0, 1.0]) * rng.uniform(0.07, 0.12) * length
                points.append((a + b) / 2.0 + offset * normal)
                flags.append(False)
            points.append(b)
            if i < len(chain) - 1:
                flags.append(True)
        roads.append(RoadSpec(road_id, chain[0], chain[-1], np.array(points), tuple(flags), lanes))
    junctions = tuple(int(n) for n in range(n_nodes) if degree[n] >= 3)
    return Layout(node_xy, junctions, roundabouts, tuple(roads))
