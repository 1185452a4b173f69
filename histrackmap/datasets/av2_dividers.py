"""AV2 dividers: lane boundaries shared by neighbouring lanes, chained along the lane graph.

MapTracker's rule (docs/data.md), step by step:

1. lane segments whose polygon intersects the patch (city frame) and are not intersections;
2. left boundaries of lanes with a left neighbour, right boundaries of lanes with a right
   neighbour; the double seen from the neighbour dropped (left pass first, then right pass);
3. per side, near-duplicates dropped (buffer 0.01 m IoU >= 0.9, first one kept);
4. per side, each lane's first predecessor / successor re-pointed at it (MapTracker's
   `reassign_graph_attribute`), boundaries chained into a directed graph on their vertices
   rounded to the millimetre, every root-to-leaf simple path taken (networkx's `all_simple_paths`
   order: roots, then leaves in node insertion order, depth first in edge insertion order);
5. each path `simplify(0.2, preserve_topology=True)`.

`LaneGraph` holds what does not change between frames (arrays, polygons and their STRtree, the
duplicate tests), built once per log; `LaneGraph.paths(patch)` runs the steps for one frame.
The later, frame-local steps (clip, ego frame, dedupe, join ends, drop those on a boundary) are
`local_dividers` and `drop_boundary_dividers`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon
from shapely.strtree import STRtree

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

LEFT, RIGHT = 0, 1
LANE_DUPLICATE_BUFFER_M = 0.01
LANE_DUPLICATE_IOU = 0.9
PATH_SIMPLIFY_M = 0.2
LOCAL_DUPLICATE_BUFFER_M = 0.1
LOCAL_DUPLICATE_IOU = 0.9
JOIN_ENDS_M = 0.1
ON_BOUNDARY_BUFFER_M = 0.3
ON_BOUNDARY_AREA_PER_M = 0.2


@dataclass(frozen=True)
class LaneRecord:
    """The parts of an av2 `LaneSegment` the divider rule reads."""

    lane_id: int
    is_intersection: bool
    left_neighbor_id: int | None
    right_neighbor_id: int | None
    predecessors: tuple[int, ...]
    successors: tuple[int, ...]
    left_xyz: FloatArray  # (n, 3) city frame
    right_xyz: FloatArray

    @classmethod
    def from_av2(cls, lane) -> "LaneRecord":  # noqa: ANN001 - av2.map.lane_segment.LaneSegment
        return cls(int(lane.id), bool(lane.is_intersection), lane.left_neighbor_id, lane.right_neighbor_id,
                   tuple(int(p) for p in lane.predecessors), tuple(int(s) for s in lane.successors),
                   np.asarray(lane.left_lane_boundary.xyz, dtype=np.float64),
                   np.asarray(lane.right_lane_boundary.xyz, dtype=np.float64))


class LaneGraph:
    """The lane segments of one log map, prepared once and queried per frame."""

    def __init__(self, lanes: Sequence[LaneRecord]):
        self.lanes = tuple(lanes)
        self.index_of = {lane.lane_id: i for i, lane in enumerate(self.lanes)}
        # boundary b = 2 * lane_index + side, side LEFT / RIGHT
        self._xyz = [xyz for lane in self.lanes for xyz in (lane.left_xyz, lane.right_xyz)]
        self._rounded = [np.round(xyz, 3) + 0.0 for xyz in self._xyz]  # + 0.0 folds -0.0 into 0.0
        polygons = [Polygon(np.concatenate([lane.right_xyz, lane.left_xyz[::-1], lane.right_xyz[:1]]))
                    for lane in self.lanes]
        valid_mask = shapely.is_valid(np.asarray(polygons, dtype=object)) if polygons else np.zeros(0, dtype=bool)
        valid = np.flatnonzero(valid_mask)
        self.invalid_polygon_lane_ids = tuple(self.lanes[i].lane_id for i in np.flatnonzero(~valid_mask))
        self._polygon_lane = valid
        self._tree = STRtree([polygons[i] for i in valid])
        self._buffers: dict[int, object] = {}
        self._duplicate: dict[tuple[int, int], bool] = {}

    # ---- step 1 -------------------------------------------------------------------------
    def nearby_lanes(self, patch: Polygon) -> list[int]:
        """Indices (map order) of the non-intersection lanes whose valid polygon meets the patch."""
        hits = np.sort(self._polygon_lane[self._tree.query(patch, predicate="intersects")])
        return [int(i) for i in hits if not self.lanes[i].is_intersection]

    # ---- steps 2-5 ----------------------------------------------------------------------
    def paths(self, patch: Polygon) -> list[FloatArray]:
        """Simplified root-to-leaf divider paths (city frame, 3-D), left side first, then right."""
        left, right = self._sided_boundaries(self.nearby_lanes(patch))
        out: list[FloatArray] = []
        for side, lanes in ((LEFT, left), (RIGHT, right)):
            lanes = self._drop_duplicates(lanes, side)
            out.extend(self._side_paths(lanes, side))
        return out

    def _sided_boundaries(self, nearby: list[int]) -> tuple[list[int], list[int]]:
        lanes = self.lanes
        left = {lanes[i].lane_id: i for i in nearby if lanes[i].left_neighbor_id is not None}
        right = {lanes[i].lane_id: i for i in nearby if lanes[i].right_neighbor_id is not None}
        for i in list(left.values()):
            right.pop(lanes[i].left_neighbor_id, None)
        for i in list(right.values()):
            left.pop(lanes[i].right_neighbor_id, None)
        return list(left.values()), list(right.values())

    def _drop_duplicates(self, lanes: list[int], side: int) -> list[int]:
        kept: list[int] = []
        for i in lanes:
            b = 2 * i + side
            if not any(self._is_duplicate(b, 2 * k + side) for k in kept):
                kept.append(i)
        return kept

    def _is_duplicate(self, a: int, b: int) -> bool:
        key = (a, b) if a < b else (b, a)
        hit = self._duplicate.get(key)
        if hit is None:
            buf_a, buf_b = self._buffer(a), self._buffer(b)
            hit = False
            if shapely.intersects(shapely.envelope(buf_a), shapely.envelope(buf_b)):
                # IoU is symmetric; one fixed operand order keeps the cache exact
                inter = shapely.area(shapely.intersection(buf_a, buf_b))
                union = shapely.area(shapely.union(buf_a, buf_b))
                hit = bool(inter / union >= LANE_DUPLICATE_IOU)
            self._duplicate[key] = hit
        return hit

    def _buffer(self, b: int):  # noqa: ANN202 - shapely Polygon
        buf = self._buffers.get(b)
        if buf is None:
            buf = shapely.buffer(shapely.linestrings(self._xyz[b]), LANE_DUPLICATE_BUFFER_M)
            self._buffers[b] = buf
        return buf

    def _links(self, lanes: list[int]) -> tuple[dict[int, list[int]], dict[int, list[int]]]:
        """MapTracker's `reassign_graph_attribute`: first predecessor / successor re-pointed."""
        ids = [self.lanes[i].lane_id for i in lanes]
        present = set(ids)
        preds = {lid: list(self.lanes[i].predecessors) for lid, i in zip(ids, lanes)}
        succs = {lid: list(self.lanes[i].successors) for lid, i in zip(ids, lanes)}
        for lid in ids:
            p = preds[lid]
            if p:
                if p[0] not in present or p[0] == lid:
                    preds[lid] = []
                else:
                    succs[p[0]] = [lid]
        for lid in ids:
            s = succs[lid]
            if s:
                if s[0] not in present or s[0] == lid:
                    succs[lid] = []
                else:
                    preds[s[0]] = [lid]
        return preds, succs

    def _side_paths(self, lanes: list[int], side: int) -> list[FloatArray]:
        if not lanes:
            return []
        preds, succs = self._links(lanes)
        index_of = self.index_of
        present = {self.lanes[i].lane_id for i in lanes}
        edges: list[FloatArray] = []  # (k, 2, 3) blocks in networkx insertion order
        for i in lanes:
            pts = self._rounded[2 * i + side]
            lid = self.lanes[i].lane_id
            edges.append(np.stack([pts[:-1], pts[1:]], axis=1))
            start, end = pts[0], pts[-1]
            links = [(self._rounded[2 * index_of[p] + side][-1], start) for p in preds[lid] if p in present]
            links += [(end, self._rounded[2 * index_of[s] + side][0]) for s in succs[lid] if s in present]
            links = [(u, v) for u, v in links if not np.array_equal(u, v)]
            if links:
                edges.append(np.asarray(links, dtype=np.float64))
        node_xyz, paths = root_to_leaf_paths(np.concatenate(edges, axis=0))
        if not paths:
            return []
        lines = shapely.linestrings(node_xyz[np.concatenate(paths)],
                                    indices=np.repeat(np.arange(len(paths)), [len(p) for p in paths]))
        simplified = shapely.simplify(lines, PATH_SIMPLIFY_M, preserve_topology=True)
        return [np.asarray(shapely.get_coordinates(g, include_z=True)) for g in simplified]


def root_to_leaf_paths(edge_xyz: FloatArray) -> tuple[FloatArray, list[IntArray]]:
    """All simple root-to-leaf paths of the directed graph given as (E, 2, 3) endpoint pairs.

    Nodes are the distinct points (ids in order of first appearance, as networkx inserts them);
    duplicate edges count once. Returns the node coordinates and, per path, its node ids, in
    networkx's `all_simple_paths(G, root, leaf)` order over roots then leaves (insertion order).

    Runs of pass-through nodes (one edge in, one out) are contracted into segments with numpy
    (pointer jumping), so the depth-first search only visits junctions, roots and leaves.
    """
    flat = edge_xyz.reshape(-1, 3)
    node_of, n_nodes, first = _first_occurrence_ids(flat)
    node_xyz = flat[first]
    pair = node_of.reshape(-1, 2)
    _, first_edge = np.unique(pair[:, 0] * n_nodes + pair[:, 1], return_index=True)
    eu, ev = pair[np.sort(first_edge)].T  # unique edges in insertion order
    out_deg = np.bincount(eu, minlength=n_nodes)
    in_deg = np.bincount(ev, minlength=n_nodes)
    self_loop = np.zeros(n_nodes, dtype=bool)
    self_loop[eu[eu == ev]] = True
    chain = (in_deg == 1) & (out_deg == 1) & ~self_loop
    succ = np.full(n_nodes, -1)
    succ[eu] = ev
    pred = np.full(n_nodes, -1)
    pred[ev] = eu

    nodes = np.arange(n_nodes)
    terminal, steps = _jump(np.where(chain, succ, nodes), chain.astype(np.int64))
    head, _ = _jump(np.where(chain & chain[np.maximum(pred, 0)] & (pred >= 0), pred, nodes),
                    np.zeros(n_nodes, dtype=np.int64))
    members = np.flatnonzero(chain)
    members = members[np.lexsort((-steps[members], head[members]))]  # per head, in path order
    run_start = {int(h): s for h, s in zip(*np.unique(head[members], return_index=True))}
    run_len = {int(h): c for h, c in zip(*np.unique(head[members], return_counts=True))}

    # contracted adjacency of every non-chain node, in edge insertion order
    adjacency: dict[int, list[tuple[int, IntArray]]] = {}
    for u, v in zip(eu[~chain[eu]].tolist(), ev[~chain[eu]].tolist()):
        if chain[v]:
            s = run_start[v]
            target = int(terminal[v])
            seq = np.append(members[s:s + run_len[v]], target)
        else:
            target = v
            seq = np.array([v])
        adjacency.setdefault(u, []).append((target, seq))

    leaf_rank = np.full(n_nodes, -1)
    leaves = np.flatnonzero(out_deg == 0)
    leaf_rank[leaves] = np.arange(len(leaves))
    paths: list[IntArray] = []
    for root in np.flatnonzero(in_deg == 0).tolist():
        found: list[tuple[int, IntArray]] = []
        _depth_first(root, adjacency, leaf_rank, found)
        found.sort(key=lambda item: item[0])  # stable: DFS order within each leaf
        paths.extend(p for _, p in found)
    return node_xyz, paths


def _depth_first(root: int, adjacency: dict[int, list[tuple[int, IntArray]]], leaf_rank: IntArray,
                 found: list[tuple[int, IntArray]]) -> None:
    on_path = {root}
    trail: list[IntArray] = [np.array([root])]
    stack = [iter(adjacency.get(root, ()))]
    while stack:
        step = next(stack[-1], None)
        if step is None:
            stack.pop()
            on_path.discard(int(trail.pop()[-1]))
            continue
        target, seq = step
        if target in on_path:
            continue
        if leaf_rank[target] >= 0:
            found.append((int(leaf_rank[target]), np.concatenate(trail + [seq])))
            continue
        on_path.add(target)
        trail.append(seq)
        stack.append(iter(adjacency.get(target, ())))


def _jump(pointer: IntArray, weight: IntArray) -> tuple[IntArray, IntArray]:
    """Pointer jumping: where each pointer chain ends, and the summed weight along the way."""
    pointer, weight = pointer.copy(), weight.copy()
    for _ in range(max(1, int(np.ceil(np.log2(max(len(pointer), 2)))) + 1)):
        weight = weight + weight[pointer]
        pointer = pointer[pointer]
    return pointer, weight


def _first_occurrence_ids(rows: FloatArray) -> tuple[IntArray, int, IntArray]:
    """Id per row (distinct rows numbered by first appearance), the count, and each id's first row."""
    _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[inverse.reshape(-1)], len(first), first[order]
