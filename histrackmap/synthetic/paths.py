"""Planar reference paths built from exact primitives (straight lines and circular arcs).

A road's reference line is a `RefPath`: waypoints joined by straight lines whose corners are rounded
by tangent circular arcs (fillets). Points, unit tangents and left normals are evaluated exactly at
any arc length, so an offset curve (`offset_points`) is exact too: the offset of a line is a line
and the offset of an arc is a concentric arc. Intersection connectors are cubic Bezier curves
(`bezier_points`), sampled densely.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from histrackmap.geometry import exact

FloatArray = NDArray[np.float64]

ARC_STEP_M = 1.0  # sample spacing on arcs: chord error 1/(8R) m, under 7 mm for R >= 20 m


def arc_lengths(points: FloatArray) -> FloatArray:
    """Arc length from a polyline's first vertex to each of its vertices, shape (N,), starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


@dataclass(frozen=True, eq=False)
class RefPath:
    """A C1 path of line and arc primitives, parameterised by arc length `s` from its start.

    Primitive k starts at arc length `starts_s[k]` at point `origins[k]` with heading
    `headings[k]` (rad) and has signed curvature `curvatures[k]` (0 for a line, 1/R turning left).
    """

    starts_s: FloatArray
    lengths: FloatArray
    origins: FloatArray
    headings: FloatArray
    curvatures: FloatArray

    @property
    def length(self) -> float:
        return float(self.starts_s[-1] + self.lengths[-1])

    def _locate(self, s: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        k = np.clip(np.searchsorted(self.starts_s, s, side="right") - 1, 0, len(self.starts_s) - 1)
        return k, s - self.starts_s[k]

    def evaluate(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Points (N, 2) and unit tangents (N, 2) at arc lengths `s` (clipped to the path)."""
        k, u = self._locate(s)
        h0 = self.headings[k]
        kappa = self.curvatures[k]
        heading = h0 + kappa * u
        straight = np.abs(kappa) < 1e-12
        safe = np.where(straight, 1.0, kappa)
        # exact integral of (cos h, sin h) along a constant-curvature piece
        dx = np.where(straight, u * np.cos(h0), (np.sin(heading) - np.sin(h0)) / safe)
        dy = np.where(straight, u * np.sin(h0), (np.cos(h0) - np.cos(heading)) / safe)
        points = self.origins[k] + np.stack([dx, dy], axis=-1)
        tangents = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        return points, tangents

    def heading_at(self, s: FloatArray) -> FloatArray:
        k, u = self._locate(s)
        return self.headings[k] + self.curvatures[k] * u

    def curvature_at(self, s: FloatArray) -> FloatArray:
        k, _ = self._locate(s)
        return self.curvatures[k]

    def offset_points(self, s: FloatArray, offsets_m: FloatArray) -> FloatArray:
        """Points at lateral offsets (positive = left of the direction of travel)."""
        points, tangents = self.evaluate(s)
        normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=-1)
        return points + np.asarray(offsets_m, dtype=np.float64)[:, None] * normals

    def stations(self, s0: float, s1: float, breaks: FloatArray = np.zeros(0),
                 arc_step_m: float = ARC_STEP_M) -> FloatArray:
        """Sorted arc lengths in [s0, s1] that sample the path exactly enough for its offsets.

        Lines need only their ends; arcs get a station every `arc_step_m`. `breaks` (where an
        offset changes slope, or a lane segment ends) are always included.
        """
        if s1 <= s0:
            raise ValueError(f"empty path interval [{s0}, {s1}]")
        ends = self.starts_s + self.lengths
        pieces = [np.array([s0, s1]), self.starts_s, ends, np.asarray(breaks, dtype=np.float64)]
        for start, length, kappa in zip(self.starts_s, self.lengths, self.curvatures):
            if abs(kappa) > 1e-12:
                count = int(np.ceil(length / arc_step_m))
                pieces.append(np.linspace(start, start + length, count + 1))
        values = np.unique(np.concatenate(pieces))
        values = values[(values >= s0 - 1e-9) & (values <= s1 + 1e-9)]
        values = np.clip(values, s0, s1)
        keep = np.concatenate([[True], np.diff(values) > 1e-6])
        values = values[keep]
        values[-1] = s1
        return values


def filleted_path(waypoints: FloatArray, radii_m: FloatArray) -> RefPath:
    """Waypoints joined by lines, every interior corner rounded by an arc of the given radius.

    `radii_m[i]` belongs to interior waypoint i+1. A radius too large for its neighbouring
    segments raises ValueError (the caller picks radii that fit).
    """
    waypoints = np.asarray(waypoints, dtype=np.float64)
    if len(waypoints) < 2:
        raise ValueError("a path needs at least two waypoints")
    radii_m = np.asarray(radii_m, dtype=np.float64)
    if len(radii_m) != len(waypoints) - 2:
        raise ValueError(f"need {len(waypoints) - 2} fillet radii, got {len(radii_m)}")
    deltas = np.diff(waypoints, axis=0)
    seg_len = np.linalg.norm(deltas, axis=1)
    if np.any(seg_len < 1e-6):
        raise ValueError("repeated waypoint in a path")
    seg_heading = np.arctan2(deltas[:, 1], deltas[:, 0])
    turn = np.angle(np.exp(1j * (seg_heading[1:] - seg_heading[:-1])))  # signed, in (-pi, pi]
    tangent_len = radii_m * np.tan(np.abs(turn) / 2.0)
    used = np.zeros(len(seg_len))
    used[:-1] += tangent_len
    used[1:] += tangent_len
    if np.any(used > seg_len + 1e-9):
        raise ValueError("fillet radii too large for the path's segments")

    starts, lengths, origins, headings, curvatures = [], [], [], [], []
    s = 0.0
    cursor = waypoints[0]
    for i in range(len(seg_len)):
        line_end_dist = seg_len[i] - (tangent_len[i] if i < len(turn) else 0.0)
        line_start_dist = tangent_len[i - 1] if i > 0 else 0.0
        line_len = line_end_dist - line_start_dist
        direction = deltas[i] / seg_len[i]
        if line_len > 1e-9:
            starts.append(s), lengths.append(line_len), origins.append(cursor)
            headings.append(seg_heading[i]), curvatures.append(0.0)
            s += line_len
            cursor = cursor + direction * line_len
        if i < len(turn) and abs(turn[i]) > 1e-9:
            arc_len = radii_m[i] * abs(turn[i])
            kappa = np.sign(turn[i]) / radii_m[i]
            starts.append(s), lengths.append(arc_len), origins.append(cursor)
            headings.append(seg_heading[i]), curvatures.append(kappa)
            s += arc_len
            h1 = seg_heading[i] + turn[i]
            cursor = cursor + np.array([np.sin(h1) - np.sin(seg_heading[i]),
                                        np.cos(seg_heading[i]) - np.cos(h1)]) / kappa
    return RefPath(np.array(starts), np.array(lengths), np.array(origins), np.array(headings),
                   np.array(curvatures))


def arc_path(center: FloatArray, radius_m: float, start_angle_rad: float, sweep_rad: float) -> RefPath:
    """A single circular arc, counter-clockwise for a positive sweep."""
    center = np.asarray(center, dtype=np.float64)
    origin = center + radius_m * np.array([np.cos(start_angle_rad), np.sin(start_angle_rad)])
    direction = 1.0 if sweep_rad > 0 else -1.0
    heading = start_angle_rad + direction * np.pi / 2.0
    return RefPath(np.array([0.0]), np.array([radius_m * abs(sweep_rad)]), origin[None, :],
                   np.array([heading]), np.array([direction / radius_m]))


def bezier_points(p0: FloatArray, h0: FloatArray, p3: FloatArray, h3: FloatArray,
                  step_m: float = 0.5) -> tuple[FloatArray, FloatArray]:
    """Cubic Bezier from p0 (unit heading h0) to p3 (unit heading h3): points and unit tangents.

    Handle length 0.39 x chord approximates a circular arc for a right-angle turn.
    """
    p0, h0, p3, h3 = (np.asarray(a, dtype=np.float64) for a in (p0, h0, p3, h3))
    chord = float(exact.norm(p3 - p0))
    handle = 0.39 * chord
    c1, c2 = p0 + handle * h0, p3 - handle * h3
    count = max(8, int(np.ceil(chord * 1.3 / step_m)))
    t = np.linspace(0.0, 1.0, count + 1)[:, None]
    points = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t ** 2 * c2 + t ** 3 * p3
    deriv = 3 * (1 - t) ** 2 * (c1 - p0) + 6 * (1 - t) * t * (c2 - c1) + 3 * t ** 2 * (p3 - c2)
    tangents = deriv / np.maximum(np.linalg.norm(deriv, axis=1, keepdims=True), 1e-12)
    return points, tangents


def offset_polyline(points: FloatArray, tangents: FloatArray, offsets_m: FloatArray) -> FloatArray:
    """Offset sampled points along their left normals (positive = left)."""
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=-1)
    return points + np.asarray(offsets_m, dtype=np.float64).reshape(-1, 1) * normals
