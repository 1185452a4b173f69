"""Divider and boundary merge: a track's observations stitched, one at a time, into pieces.

MapTracker's rules (paper Sec. 3.4), re-derived so that nothing depends on the frame the merge
runs in: every decision uses distances, areas and arc lengths, never raw coordinates.

For each observation Q of a track (global frame, frame order):
1. Overlap with every piece P of the track: area(buf(P) & buf(Q)) / area(buf(Q)), `buffer_m`
   round buffers. No overlap with any piece: Q starts a new piece. Otherwise Q goes to the piece
   of largest overlap (the first one on ties). (A divider track with one piece only needs to
   know whether the buffers meet, i.e. whether the lines come within 2 x `buffer_m`; the
   stitch below answers that from its vertex distances without building the buffers.)
2. Boundaries only: overlap > `boundary_skip_covered` -> Q is not averaged in (it may still
   lengthen the piece's ends, `extend_covered_boundaries`); a closed piece (ring) is left as it
   is (Q skipped); a closed Q replaces an open piece it mostly covers.
3. Stitch (`stitch`): Q is turned to run the way P runs (arc length on P along Q's near
   vertices); the overlap is the set of vertices of either line within `match_radius_m` of the
   other and not past its ends (the longest such run along Q, if Q meets P twice); it spans
   [s0, s1] of P's arc length and [t0, t1] of Q's. Head: the longer (arc length) of P before s0
   and Q before t0; tail likewise after s1 / t1; middle: see `stitch`. No vertex in the overlap:
   the nearest pair of ends is joined if within `match_radius_m` (lines meeting end to end),
   else Q starts a new piece.
4. Boundaries only: a piece at least `min_ring_length_m` long whose start comes back within
   `close_ring_gap_m` of it (or whose end does) is cut there and closed.
5. A stitched piece that now overlaps another piece of the track absorbs it (same stitch).
Vertices carry their weight (observations averaged into them) as a third coordinate, so
shapely's simplification keeps it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.merge.config import MergeConfig

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

CLOSED_EPS_M = 1e-6  # ends this close make a ring
BUFFER_QUAD_SEGS = 4  # segments per quarter circle of the overlap buffers (GEOS default 8)
_EPS = 1e-9


@dataclass
class Piece:
    """Working state of one merged piece: (n, 3) vertices x, y, weight, and its frames."""

    coords: FloatArray
    frames: set[int] = field(default_factory=set)
    _buffer: shapely.Geometry | None = None

    def buffer(self, buffer_m: float) -> shapely.Geometry:
        if self._buffer is None:
            self._buffer = shapely.buffer(shapely.linestrings(self.coords[:, :2]), buffer_m, quad_segs=BUFFER_QUAD_SEGS)
        return self._buffer

    def replace(self, coords: FloatArray) -> None:
        self.coords = coords
        self._buffer = None

    @property
    def closed(self) -> bool:
        return is_closed(self.coords[:, :2])


def is_closed(xy: FloatArray) -> bool:
    return len(xy) >= 4 and float(np.hypot(*(xy[0] - xy[-1]))) <= CLOSED_EPS_M


def with_weight(xy: FloatArray, weight: float = 1.0) -> FloatArray:
    return np.column_stack([xy, np.full(len(xy), weight)])


def arc_lengths(xy: FloatArray) -> FloatArray:
    """Cumulative arc length at each vertex, starting at 0."""
    step = np.diff(xy, axis=0)
    return np.concatenate([[0.0], np.cumsum(np.sqrt(np.einsum("ij,ij->i", step, step)))])


def project(points: FloatArray, line: FloatArray, cum: FloatArray, segments: BoolArray | None = None,
            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Nearest point of `line` (arc lengths `cum`) to each point: (arc length s, distance d, foot).

    `segments` restricts the search to some of the line's segments (a window around the points);
    a point with none to search gets d = inf, s = 0 and itself as foot.
    """
    start = line[:-1]
    seg = line[1:] - start
    index = np.arange(len(seg)) if segments is None else np.flatnonzero(segments)
    if len(index) == 0 or len(points) == 0:
        return np.zeros(len(points)), np.full(len(points), np.inf), points.copy()
    if segments is not None:
        start, seg = start[index], seg[index]
    sx, sy = seg[:, 0], seg[:, 1]
    seg_len2 = sx * sx + sy * sy
    rx = points[:, 0:1] - start[:, 0]  # (n, m)
    ry = points[:, 1:2] - start[:, 1]
    t = np.minimum(np.maximum((rx * sx + ry * sy) / np.maximum(seg_len2, 1e-300), 0.0), 1.0)
    dx = rx - t * sx
    dy = ry - t * sy
    dist2 = dx * dx + dy * dy
    k = np.argmin(dist2, axis=1)
    rows = np.arange(len(points))
    t_k = t[rows, k]
    s = cum[index[k]] + t_k * np.sqrt(seg_len2[k])
    return s, np.sqrt(dist2[rows, k]), start[k] + t_k[:, None] * seg[k]


def _window(xy: FloatArray, margin: float) -> FloatArray:
    """Axis-aligned box (x0, y0, x1, y1) around points, grown by `margin`.

    Only a speed-up: everything within `margin` of the points lies inside it whatever the frame,
    and only such near points ever take part in a decision.
    """
    return np.concatenate([xy.min(axis=0) - margin, xy.max(axis=0) + margin])


def _segments_in(line: FloatArray, box: FloatArray) -> BoolArray:
    lo = np.minimum(line[:-1], line[1:])
    hi = np.maximum(line[:-1], line[1:])
    return (hi[:, 0] >= box[0]) & (lo[:, 0] <= box[2]) & (hi[:, 1] >= box[1]) & (lo[:, 1] <= box[3])


def _runs_against(p_xy: FloatArray, q_xy: FloatArray, t_q: FloatArray, s_of_q: FloatArray, near_q: BoolArray,
                  radius: float) -> bool:
    """True when Q runs against P: arc length on P falls along consecutive near vertices of Q.

    Steps longer than the step along Q plus the match diameter (a jump across a ring's seam, or
    between two far parts of P) do not vote.
    """
    both = near_q[:-1] & near_q[1:]
    if both.any():
        ds = np.diff(s_of_q)[both]
        dt = np.diff(t_q)[both]
        score = float(ds[np.abs(ds) <= dt + 2.0 * radius].sum())
        if abs(score) > _EPS:
            return score < 0.0
    # No usable step (a crossing or a single touching vertex): pair the ends the nearer way.
    same = np.hypot(*(p_xy[0] - q_xy[0])) + np.hypot(*(p_xy[-1] - q_xy[-1]))
    flipped = np.hypot(*(p_xy[0] - q_xy[-1])) + np.hypot(*(p_xy[-1] - q_xy[0]))
    return bool(flipped < same)


def _gap_to_nearest(values: FloatArray, sorted_reference: FloatArray) -> FloatArray:
    """Distance from each value to the nearest entry of a sorted array (inf when it is empty)."""
    if len(sorted_reference) == 0:
        return np.full(len(values), np.inf)
    right = np.clip(np.searchsorted(sorted_reference, values), 0, len(sorted_reference) - 1)
    left = np.clip(right - 1, 0, len(sorted_reference) - 1)
    return np.minimum(np.abs(values - sorted_reference[left]), np.abs(values - sorted_reference[right]))


def _beyond_ends(points: FloatArray, line: FloatArray, s: FloatArray, length: float) -> BoolArray:
    """Points whose foot on `line` is an end only because they lie past that end, along the line."""
    beyond = np.zeros(len(points), dtype=bool)
    at_start = np.flatnonzero(s <= _EPS)
    if len(at_start):
        beyond[at_start] = (points[at_start] - line[0]) @ (line[1] - line[0]) < -_EPS
    at_end = np.flatnonzero(s >= length - _EPS)
    if len(at_end):
        beyond[at_end] |= (points[at_end] - line[-1]) @ (line[-1] - line[-2]) > _EPS
    return beyond


def _main_run(over: BoolArray, t: FloatArray) -> tuple[BoolArray, float, float]:
    """Keep the longest run (arc length along Q) of consecutive overlap vertices of Q.

    Q can meet P twice (closing a ring, bridging P's two ends); the other meeting then stays in
    Q's head or tail. Returns the run's mask and the stretch of Q it spans, out to the
    neighbouring vertices (P's overlap vertices must have their foot there).
    """
    index = np.flatnonzero(over)
    breaks = np.flatnonzero(np.diff(index) > 1)
    firsts = index[np.concatenate([[0], breaks + 1])]
    lasts = index[np.concatenate([breaks, [len(index) - 1]])]
    best = int(np.argmax(t[lasts] - t[firsts]))
    first, last = firsts[best], lasts[best]
    run = np.zeros_like(over)
    run[first:last + 1] = True
    return run, float(t[max(first - 1, 0)]), float(t[min(last + 1, len(t) - 1)])


def _join_ends(p: FloatArray, q: FloatArray, reach: float) -> FloatArray | None:
    """No vertex in the overlap (lines meeting end to end): join the nearest pair of ends."""
    joins = [  # (distance between the two ends, joined vertices)
        (np.hypot(*(p[-1, :2] - q[0, :2])), lambda: np.concatenate([p, q])),
        (np.hypot(*(p[-1, :2] - q[-1, :2])), lambda: np.concatenate([p, q[::-1]])),
        (np.hypot(*(p[0, :2] - q[-1, :2])), lambda: np.concatenate([q, p])),
        (np.hypot(*(p[0, :2] - q[0, :2])), lambda: np.concatenate([q[::-1], p])),
    ]
    distance, join = min(joins, key=lambda item: item[0])
    return join() if distance <= reach else None


def stitch(p: FloatArray, q: FloatArray, config: MergeConfig, *, average: bool = True) -> FloatArray | None:
    """Stitch Q (n, 3) onto P (m, 3) (x, y, weight); None when no vertex lies in the overlap.

    `average=False` keeps P's middle as it is and only takes Q's head or tail where longer.

    Middle, ordered by arc length on P: P's vertices of [s0, s1], each averaged with its foot on
    Q, weighted by the observations each side holds (a running mean: noise averages out, and
    P's own vertices are never re-interpolated, which would pull a curve inwards frame after
    frame); Q's overlap vertices only where P has no vertex within Q's mean vertex spacing (they
    fill P's long straight stretches, averaged with their foot on P).
    """
    radius = config.match_radius_m
    p_xy, p_w = p[:, :2], p[:, 2]
    s_p = arc_lengths(p_xy)
    length_p = s_p[-1]
    box = _window(q[:, :2], radius)
    s_of_q, d_q, foot_q = project(q[:, :2], p_xy, s_p, _segments_in(p_xy, box))  # Q's vertices on P
    t_q = arc_lengths(q[:, :2])
    length_q = t_q[-1]
    if _runs_against(p_xy, q[:, :2], t_q, s_of_q, d_q <= radius, radius):
        q, s_of_q, d_q, foot_q = q[::-1], s_of_q[::-1], d_q[::-1], foot_q[::-1]
        t_q = length_q - t_q[::-1]
    q_xy, q_w = q[:, :2], q[:, 2]
    t_of_p, d_p, foot_p = np.zeros(len(p_xy)), np.full(len(p_xy), np.inf), p_xy.copy()
    in_box = (p_xy[:, 0] >= box[0]) & (p_xy[:, 0] <= box[2]) & (p_xy[:, 1] >= box[1]) & (p_xy[:, 1] <= box[3])
    t_of_p[in_box], d_p[in_box], foot_p[in_box] = project(p_xy[in_box], q_xy, t_q)  # P's vertices on Q
    over_q = (d_q <= radius) & ~_beyond_ends(q_xy, p_xy, s_of_q, length_p)
    over_p = (d_p <= radius) & ~_beyond_ends(p_xy, q_xy, t_of_p, length_q)
    if over_q.any():
        over_q, t_lo, t_hi = _main_run(over_q, t_q)
        over_p &= (t_of_p >= t_lo) & (t_of_p <= t_hi)
    any_q, any_p = bool(over_q.any()), bool(over_p.any())
    if not (any_q or any_p):
        return _join_ends(p, q, radius)
    s_near, t_near = [], []
    if any_p:
        s_near.append(s_p[over_p])
        t_near.append(t_of_p[over_p])
    if any_q:
        s_near.append(s_of_q[over_q])
        t_near.append(t_q[over_q])
    s_near, t_near = np.concatenate(s_near), np.concatenate(t_near)
    s0, s1, t0, t1 = s_near.min(), s_near.max(), t_near.min(), t_near.max()

    head = q[t_q < t0] if t0 > s0 + _EPS else p[s_p < s0]
    tail = q[t_q > t1] if (length_q - t1) > (length_p - s1) + _EPS else p[s_p > s1]

    in_mid = (s_p >= s0) & (s_p <= s1)
    if not average:
        return tidy(np.concatenate([head, p[in_mid], tail]), config.working_tolerance_m)
    w_mid_p = np.where(over_p, p_w + np.interp(t_of_p, t_q, q_w), p_w)
    a_p = (p_w / w_mid_p)[:, None]
    mid_p = np.column_stack([a_p * p_xy + (1.0 - a_p) * foot_p, w_mid_p])[in_mid]
    s_mid = s_p[in_mid]
    fill = over_q & (_gap_to_nearest(s_of_q, s_mid) >= length_q / (len(q_xy) - 1))
    if fill.any():
        w_mid_q = q_w + np.interp(s_of_q, s_p, p_w)
        a_q = (q_w / w_mid_q)[:, None]
        mid_q = np.column_stack([a_q * q_xy + (1.0 - a_q) * foot_q, w_mid_q])[fill]
        mid = np.concatenate([mid_p, mid_q])[np.argsort(np.concatenate([s_mid, s_of_q[fill]]), kind="stable")]
    else:
        mid = mid_p
    return tidy(np.concatenate([head, mid, tail]), config.working_tolerance_m)


def tidy(coords: FloatArray, tolerance_m: float) -> FloatArray:
    """Drop repeated vertices, then a light Douglas-Peucker (weights ride along as z)."""
    step = np.diff(coords[:, :2], axis=0)
    coords = coords[np.concatenate([[True], np.einsum("ij,ij->i", step, step) > _EPS * _EPS])]
    if len(coords) < 3 or tolerance_m <= 0:
        return coords
    simplified = shapely.simplify(shapely.linestrings(coords), tolerance_m, preserve_topology=False)
    return shapely.get_coordinates(simplified, include_z=True)


def close_if_ring(coords: FloatArray, config: MergeConfig) -> FloatArray:
    """Close a boundary piece that has come back to where it started.

    The piece is at least `min_ring_length_m` long and its start comes within
    `close_ring_gap_m` of its far part (or its end of its early part): it is cut where it
    passes the start (end) and closed there.
    """
    xy = coords[:, :2]
    cum = arc_lengths(xy)
    length = cum[-1]
    if len(coords) < 3 or length < config.min_ring_length_m:
        return coords
    if np.hypot(*(xy[0] - xy[-1])) <= CLOSED_EPS_M:
        closed = coords.copy()
        closed[-1, :2] = closed[0, :2]  # exactly closed
        return closed
    s, d, foot = project(xy[:1], xy, cum, cum[:-1] >= config.min_ring_length_m)
    if d[0] <= config.close_ring_gap_m:  # the start is passed again: cut there, close
        cut = np.append(foot[0], np.interp(s[0], cum, coords[:, 2]))
        return np.concatenate([coords[cum < s[0]], cut[None], coords[:1]])
    s, d, foot = project(xy[-1:], xy, cum, cum[1:] <= length - config.min_ring_length_m)
    if d[0] <= config.close_ring_gap_m:  # the end passes the start again
        cut = np.append(foot[0], np.interp(s[0], cum, coords[:, 2]))
        return np.concatenate([cut[None], coords[cum > s[0]], cut[None]])
    return coords


def _overlaps(pieces: list[Piece], obs_xy: FloatArray, obs_buffer: shapely.Geometry, buffer_m: float) -> FloatArray:
    """area(buf(piece) & buf(obs)) for every piece; each piece is first cut to a window around the
    observation (the parts farther than two buffers from it cannot reach its buffer)."""
    x0, y0, x1, y1 = _window(obs_xy, 2.0 * buffer_m + 1.0)
    lines = np.array([shapely.linestrings(piece.coords[:, :2]) for piece in pieces], dtype=object)
    near = shapely.buffer(shapely.clip_by_rect(lines, x0, y0, x1, y1), buffer_m, quad_segs=BUFFER_QUAD_SEGS)
    return np.atleast_1d(shapely.area(shapely.intersection(near, obs_buffer)))


def merge_line_track(
    observations: list[FloatArray], frames: list[int], buffers: NDArray[np.object_], *,
    boundary: bool, config: MergeConfig,
) -> list[Piece]:
    """Pieces of one divider / boundary track from its observations (global frame, frame order).

    `buffers[k]` is observation k buffered by `config.buffer_m` (computed once for the scene).
    """
    pieces: list[Piece] = []
    for xy, frame, obs_buffer in zip(observations, frames, buffers):
        q = with_weight(xy)
        if not pieces:
            pieces.append(Piece(q, {frame}))
            continue
        best = 0
        if boundary or len(pieces) > 1:
            inter = _overlaps(pieces, xy, obs_buffer, config.buffer_m)
            best = int(np.argmax(inter))
            covered = float(inter[best]) / float(shapely.area(obs_buffer))
            if covered <= 0.0:
                pieces.append(Piece(q, {frame}))
                continue
        piece = pieces[best]
        if boundary:
            if covered > config.boundary_skip_covered or piece.closed:
                piece.frames.add(frame)
                if config.extend_covered_boundaries and not piece.closed:
                    extended = stitch(piece.coords, q, config, average=False)
                    if extended is not None:
                        piece.replace(close_if_ring(extended, config))
                continue
            if is_closed(xy):
                piece_area = float(shapely.area(piece.buffer(config.buffer_m)))
                if float(inter[best]) / piece_area >= config.ring_replace_covered:
                    piece.replace(q)
                    piece.frames.add(frame)
                else:
                    pieces.append(Piece(q, {frame}))
                continue
        merged = stitch(piece.coords, q, config)
        if merged is None:
            pieces.append(Piece(q, {frame}))
            continue
        piece.replace(close_if_ring(merged, config) if boundary else merged)
        piece.frames.add(frame)
        if len(pieces) > 1:
            _absorb_overlapping(pieces, best, boundary=boundary, config=config)
    return pieces


def _absorb_overlapping(pieces: list[Piece], index: int, *, boundary: bool, config: MergeConfig) -> None:
    """A piece that grew into other pieces of its track takes them in (step 5)."""
    while len(pieces) > 1:
        grown = pieces[index]
        if boundary and grown.closed:
            return
        others = [j for j in range(len(pieces)) if j != index]
        inter = _overlaps([pieces[j] for j in others], grown.coords[:, :2], grown.buffer(config.buffer_m), config.buffer_m)
        hit = np.flatnonzero(inter > 0.0)
        if len(hit) == 0:
            return
        j = others[int(hit[0])]
        other = pieces[j]
        if boundary and other.closed:
            return
        merged = stitch(grown.coords, other.coords, config)
        if merged is None:
            return
        grown.replace(close_if_ring(merged, config) if boundary else merged)
        grown.frames |= other.frames
        del pieces[j]
        index = index if j > index else index - 1
