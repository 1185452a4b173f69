"""Geometry of one road between two junctions: lanes, dividers, crosswalks, stop lines, surface.

Lateral offsets are measured from the reference line (positive = left of the a->b direction).
Forward (a->b) lanes lie right of it, backward lanes left; with a median the two directions are
`median_m` apart. A lane drop narrows the outermost forward lane to zero over a taper.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from histrackmap.geometry import exact
from histrackmap.synthetic.elements import (
    Crosswalk, DividerKind, DividerLine, DrivablePatch, FloatArray, LaneSegment, MarkType, StopLine,
)
from histrackmap.synthetic.layout import RoadSpec
from histrackmap.synthetic.paths import RefPath, arc_lengths, filleted_path

SEGMENT_MAX_M = 40.0
CROSSWALK_GAP_M = 1.0  # junction edge to the crosswalk
CROSSWALK_WIDTH_M = 4.0
PAINT_GAP_M = 2.0  # crosswalk (or junction) to where lane paint starts
STOP_LINE_WIDTH_M = 0.4
MEDIAN_BAND_M = 12.0  # full-width road at each end before the median island starts
TAPER_M = 35.0
DASH_M, GAP_M = 3.0, 6.0
STUB_M = 16.0  # straight road beyond the junction radius (crosswalk, stop line, lane paint)
OVERLAP_M = 0.5  # adjacent surface patches overlap so their union has no seams


class IdCounter:
    """Deterministic ids in creation order."""

    def __init__(self, start: int):
        self._counter = itertools.count(start)

    def __call__(self) -> int:
        return next(self._counter)


@dataclass(frozen=True, eq=False)
class LaneEnd:
    lane_id: int
    point: FloatArray  # centre of the lane's end cross-section
    width_m: float


@dataclass(frozen=True, eq=False)
class ArmEnd:
    """A road end as seen from its junction; lanes are ordered inner (centre) to outer (curb)."""

    node: int
    road_id: int
    outward: FloatArray  # unit vector from the junction along the road
    left_corner: FloatArray  # curb point on the left of `outward`, at the junction edge
    right_corner: FloatArray
    incoming: tuple[LaneEnd, ...]
    outgoing: tuple[LaneEnd, ...]


@dataclass(eq=False)
class RoadGeometry:
    path: RefPath
    s_a: float
    s_b: float
    lanes: list[LaneSegment] = field(default_factory=list)
    dividers: list[DividerLine] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    stop_lines: list[StopLine] = field(default_factory=list)
    patches: list[DrivablePatch] = field(default_factory=list)
    arms: dict[str, ArmEnd] = field(default_factory=dict)


def fillet_radii(spec: RoadSpec, radius_a: float, radius_b: float, rng: np.random.Generator) -> np.ndarray:
    """Corner radii that keep straight stubs of `radius + STUB_M` at both junctions."""
    points = spec.waypoints
    seg = np.diff(points, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs(np.angle(np.exp(1j * (heading[1:] - heading[:-1]))))
    half_width = max(spec.lanes.half_width_m("fwd", "a"), spec.lanes.half_width_m("bwd", "a"))
    radii = []
    last = len(seg_len) - 1
    for i, (angle, is_bend) in enumerate(zip(turn, spec.bend_flags)):
        before = seg_len[i] - (radius_a + STUB_M) if i == 0 else seg_len[i] / 2.0
        after = seg_len[i + 1] - (radius_b + STUB_M) if i + 1 == last else seg_len[i + 1] / 2.0
        available = min(before, after)
        if angle < 1e-6:
            radii.append(50.0)
            continue
        fit = available / np.tan(angle / 2.0)
        wanted = rng.uniform(25.0, 45.0) if is_bend else 400.0
        radius = min(wanted, fit)
        if radius < half_width + 8.0:
            raise ValueError(f"road {spec.id}: no room for a curve of radius >= {half_width + 8.0:.1f} m "
                             f"(blocks too small for its lanes)")
        radii.append(radius)
    return np.array(radii)


def _dash_intervals(mark: MarkType, u0: float, u1: float) -> np.ndarray:
    if mark == MarkType.NONE or u1 <= u0:
        return np.zeros((0, 2))
    if mark in (MarkType.DASHED_WHITE, MarkType.DASHED_YELLOW):
        starts = np.arange(u0, u1, DASH_M + GAP_M)
        return np.stack([starts, np.minimum(starts + DASH_M, u1)], axis=1)
    return np.array([[u0, u1]])


class _RoadBuilder:
    def __init__(self, spec: RoadSpec, path: RefPath, s_a: float, s_b: float, crosswalk_a: bool,
                 crosswalk_b: bool, rng: np.random.Generator, ids: IdCounter):
        self.spec, self.path, self.ids, self.rng = spec, path, ids, rng
        self.lay = spec.lanes
        self.geo = RoadGeometry(path, s_a, s_b)
        self.crosswalk = {"a": crosswalk_a, "b": crosswalk_b}
        zone_a = (CROSSWALK_GAP_M + CROSSWALK_WIDTH_M if crosswalk_a else 0.0) + PAINT_GAP_M
        zone_b = (CROSSWALK_GAP_M + CROSSWALK_WIDTH_M if crosswalk_b else 0.0) + PAINT_GAP_M
        self.paint_s = (s_a + zone_a, s_b - zone_b)
        self.drop = None
        if self.lay.lane_drop:
            start = s_a + (s_b - s_a) * rng.uniform(0.3, 0.45)
            self.drop = (start, start + TAPER_M)

    # lateral offsets as functions of s -----------------------------------------------------
    def fwd_bounds(self, k: int, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(left, right) offsets of forward lane k (inner = left)."""
        m2, w = self.lay.median_m / 2.0, self.lay.lane_width_m
        left = np.full_like(s, -(m2 + k * w))
        right = np.full_like(s, -(m2 + (k + 1) * w))
        if self.drop is not None and k == self.lay.n_fwd - 1:
            right = np.interp(s, self.drop, [-(m2 + (k + 1) * w), -(m2 + k * w)])
        return left, right

    def bwd_bounds(self, k: int, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(inner, outer) offsets of backward lane k; inner is its left boundary."""
        m2, w = self.lay.median_m / 2.0, self.lay.lane_width_m
        return np.full_like(s, m2 + k * w), np.full_like(s, m2 + (k + 1) * w)

    def fwd_curb(self, s: FloatArray) -> FloatArray:
        return self.fwd_bounds(self.lay.n_fwd - 1, s)[1]

    def bwd_curb(self, s: FloatArray) -> FloatArray:
        return self.bwd_bounds(self.lay.n_bwd - 1, s)[1]

    def breaks(self) -> FloatArray:
        return np.array(self.drop) if self.drop is not None else np.zeros(0)

    def line(self, s0: float, s1: float, offset_fn) -> tuple[FloatArray, FloatArray]:  # noqa: ANN001
        s = self.path.stations(s0, s1, self.breaks())
        return s, self.path.offset_points(s, offset_fn(s))

    # lanes ------------------------------------------------------------------------------------
    def build_lanes(self) -> None:
        geo, lay = self.geo, self.lay
        cuts = [geo.s_a, geo.s_b] + ([] if self.drop is None else list(self.drop))
        cuts = np.unique(cuts)
        edges = [cuts[0]]
        for a, b in zip(cuts[:-1], cuts[1:]):
            count = int(np.ceil((b - a) / SEGMENT_MAX_M))
            edges.extend(np.linspace(a, b, count + 1)[1:])
        intervals = list(zip(edges[:-1], edges[1:]))
        drop_end = self.drop[1] if self.drop is not None else np.inf

        def exists(side: str, k: int, a: float) -> bool:
            if side == "fwd" and self.drop is not None and k == lay.n_fwd - 1:
                return a < drop_end - 1e-6
            return True

        ids: dict[tuple[str, int, int], int] = {}
        for i, (a, _) in enumerate(intervals):
            for side, count in (("fwd", lay.n_fwd), ("bwd", lay.n_bwd)):
                for k in range(count):
                    if exists(side, k, a):
                        ids[(side, k, i)] = self.ids()
        last = len(intervals) - 1
        for (side, k, i), lane_id in ids.items():
            a, b = intervals[i]
            s = self.path.stations(a, b, self.breaks())
            if side == "fwd":
                left_off, right_off = self.fwd_bounds(k, s)
                order = slice(None)
                nxt, prv = (side, k, i + 1), (side, k, i - 1)
            else:
                left_off, right_off = self.bwd_bounds(k, s)
                order = slice(None, None, -1)
                nxt, prv = (side, k, i - 1), (side, k, i + 1)
            other = "bwd" if side == "fwd" else "fwd"
            count = lay.n_fwd if side == "fwd" else lay.n_bwd
            left_id = ids.get((side, k - 1, i)) if k > 0 else (ids.get((other, 0, i)) if lay.median_m == 0 else None)
            right_id = ids.get((side, k + 1, i)) if k + 1 < count else None
            left_mark = MarkType.DASHED_WHITE if k > 0 else lay.center_mark
            right_mark = MarkType.DASHED_WHITE if right_id is not None else MarkType.NONE
            geo.lanes.append(LaneSegment(
                id=lane_id,
                left_boundary=self.path.offset_points(s, left_off)[order],
                right_boundary=self.path.offset_points(s, right_off)[order],
                centerline=self.path.offset_points(s, (left_off + right_off) / 2.0)[order],
                left_mark=left_mark, right_mark=right_mark,
                left_neighbor_id=left_id, right_neighbor_id=right_id,
                predecessors=tuple(x for x in [ids.get(prv)] if x is not None),
                successors=tuple(x for x in [ids.get(nxt)] if x is not None),
                is_intersection=False, block_id=self.spec.id))
        self._ends(ids, intervals, last)

    def _ends(self, ids: dict, intervals: list, last: int) -> None:
        lanes = {lane.id: lane for lane in self.geo.lanes}
        lay, path = self.lay, self.path

        def lane_end(lane_id: int, at_start: bool) -> LaneEnd:
            lane = lanes[lane_id]
            i = 0 if at_start else -1
            width = float(exact.norm(lane.left_boundary[i] - lane.right_boundary[i]))
            return LaneEnd(lane_id, lane.centerline[i], width)

        for end, s, sign in (("a", self.geo.s_a, 1.0), ("b", self.geo.s_b, -1.0)):
            _, tangent = path.evaluate(np.array([s]))
            outward = sign * tangent[0]
            ia = 0 if end == "a" else last
            fwd = [ids[("fwd", k, ia)] for k in range(lay.n_fwd) if ("fwd", k, ia) in ids]
            bwd = [ids[("bwd", k, ia)] for k in range(lay.n_bwd)]
            hi = path.offset_points(np.array([s]), self.bwd_curb(np.array([s])))[0]
            lo = path.offset_points(np.array([s]), self.fwd_curb(np.array([s])))[0]
            if end == "a":  # bwd lanes arrive at a, fwd lanes leave it
                incoming = tuple(lane_end(x, at_start=False) for x in bwd)
                outgoing = tuple(lane_end(x, at_start=True) for x in fwd)
                left, right = hi, lo
                node = self.spec.node_a
            else:
                incoming = tuple(lane_end(x, at_start=False) for x in fwd)
                outgoing = tuple(lane_end(x, at_start=True) for x in bwd)
                left, right = lo, hi
                node = self.spec.node_b
            self.geo.arms[end] = ArmEnd(node, self.spec.id, outward, left, right, incoming, outgoing)

    # paint ------------------------------------------------------------------------------------
    def build_dividers(self) -> None:
        geo, lay = self.geo, self.lay
        jobs = []
        if lay.median_m == 0:
            jobs.append((lambda s: np.zeros_like(s), geo.s_b, lay.center_mark, DividerKind.ROAD, False))
        for k in range(1, lay.n_fwd):
            end = self.drop[1] if (self.drop is not None and k == lay.n_fwd - 1) else geo.s_b
            jobs.append((lambda s, k=k: self.fwd_bounds(k, s)[0], end, MarkType.DASHED_WHITE, DividerKind.LANE, False))
        for k in range(1, lay.n_bwd):
            jobs.append((lambda s, k=k: self.bwd_bounds(k, s)[0], geo.s_b, MarkType.DASHED_WHITE, DividerKind.LANE, True))
        for offset_fn, s_end, mark, kind, reverse in jobs:
            s, points = self.line(geo.s_a, s_end, offset_fn)
            arc = arc_lengths(points)
            paint_end = min(self.paint_s[1], s_end) if s_end >= geo.s_b - 1e-6 else s_end
            u0, u1 = np.interp([self.paint_s[0], paint_end], s, arc)
            if reverse:
                points, (u0, u1) = points[::-1], (arc[-1] - u1, arc[-1] - u0)
            geo.dividers.append(DividerLine(self.ids(), points, mark, kind, self.spec.id, _dash_intervals(mark, u0, u1)))

    def build_crossings(self) -> None:
        geo, path = self.geo, self.path
        for end in ("a", "b"):
            sign = 1.0 if end == "a" else -1.0
            s_edge = geo.s_a if end == "a" else geo.s_b
            s1 = s_edge + sign * CROSSWALK_GAP_M
            s2 = s1 + sign * CROSSWALK_WIDTH_M
            if self.crosswalk[end]:
                edges = []
                for s in (s1, s2):
                    ss = np.array([s, s])
                    edges.append(path.offset_points(ss, np.array([self.bwd_curb(ss)[0], self.fwd_curb(ss)[0]])))
                geo.crosswalks.append(Crosswalk(self.ids(), edges[0], edges[1], self.spec.id))
            # stop line across the lanes arriving at this end, just before the lane paint starts
            s_stop = (self.paint_s[0] if end == "a" else self.paint_s[1]) - sign * (PAINT_GAP_M / 2.0)
            ss = np.array([s_stop, s_stop])
            m2 = self.lay.median_m / 2.0
            across = np.array([m2, self.bwd_curb(ss)[0]]) if end == "a" else np.array([-m2, self.fwd_curb(ss)[0]])
            geo.stop_lines.append(StopLine(self.ids(), path.offset_points(ss, across), self.spec.id))

    def build_surface(self) -> None:
        geo, lay = self.geo, self.lay
        block = self.spec.id

        def patch(s0: float, s1: float, low_fn, high_fn) -> None:  # noqa: ANN001
            _, right = self.line(s0, s1, low_fn)
            _, left = self.line(s0, s1, high_fn)
            ring = np.concatenate([right, left[::-1]], axis=0)  # counter-clockwise
            geo.patches.append(DrivablePatch(self.ids(), ring, False, block))

        if lay.median_m == 0:
            patch(geo.s_a, geo.s_b, self.fwd_curb, self.bwd_curb)
            return
        m2 = lay.median_m / 2.0
        mid0, mid1 = geo.s_a + MEDIAN_BAND_M, geo.s_b - MEDIAN_BAND_M
        patch(geo.s_a, mid0, self.fwd_curb, self.bwd_curb)
        patch(mid1, geo.s_b, self.fwd_curb, self.bwd_curb)
        patch(mid0 - OVERLAP_M, mid1 + OVERLAP_M, self.fwd_curb, lambda s: np.full_like(s, -m2))
        patch(mid0 - OVERLAP_M, mid1 + OVERLAP_M, lambda s: np.full_like(s, m2), self.bwd_curb)


def build_road(spec: RoadSpec, radius_a: float, radius_b: float, crosswalk_a: bool, crosswalk_b: bool,
               rng: np.random.Generator, ids: IdCounter) -> RoadGeometry:
    """All elements of one road; its ends sit `radius_a` / `radius_b` from the junction centres."""
    path = filleted_path(spec.waypoints, fillet_radii(spec, radius_a, radius_b, rng))
    s_a, s_b = radius_a, path.length - radius_b
    if s_b - s_a < 2 * STUB_M:
        raise ValueError(f"road {spec.id} is too short ({s_b - s_a:.1f} m) between its junctions")
    builder = _RoadBuilder(spec, path, s_a, s_b, crosswalk_a, crosswalk_b, rng, ids)
    builder.build_lanes()
    builder.build_dividers()
    builder.build_crossings()
    builder.build_surface()
    return builder.geo
