"""Joining a scene's element into the city element it matched.

Lines (dividers, boundaries):
- "replace", GlobalMapNet's `_part_update` (`match_replace_mode.py`): both lines simplified; the
  scene's line turned to run the way the city line runs (its head projects before its tail);
  the city vertices whose projection falls inside the scene line's projected span are replaced by
  the scene line's vertices; simplified again.
- "average": `histrackmap.merge.lines.stitch` (our per-scene merge's running mean; every vertex
  carries the number of drives averaged into it), falling back to "replace" where the lines
  share no stretch within the stitch's match radius.
- "mean" (`mean_splice`): "replace"'s extent (the scene's line takes the stretch it projects
  onto), but each of the scene's vertices that projects inside the city line, within `reach_m`,
  is first moved to the running mean of the drives: (scene vertex + w x its foot on the city
  line) / (1 + w), w the drives already averaged there. The city line is the mean of its drives,
  not the last drive's.
Ped crossings (rings): "replace" takes the scene's ring; "average" resamples both rings to
`RING_POINTS`, aligns the scene's ring to the city's (the cyclic shift of least squared distance)
and averages vertex by vertex, weighted by drives.
Scores: "length" (GlobalMapNet's rule): length-weighted, the new score is
(s_city x (L_new - L_scene) + s_scene x L_scene) / L_new with L_new = max(length of the result, L_scene).
"evidence": each drive that sees the element is independent evidence for it (a noisy-or),
1 - (1 - s_city)(1 - s_scene): an element seen by many drives outranks one seen once.
"""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.geometry.polyline import polyline_length, resample_polyline
from histrackmap.merge.config import MergeConfig
from histrackmap.merge.lines import stitch, tidy

FloatArray = NDArray[np.float64]
RING_POINTS = 200
_STITCH = MergeConfig(working_tolerance_m=0.0)


def simplify_line(xy: FloatArray, tolerance_m: float) -> FloatArray:
    if tolerance_m <= 0 or len(xy) < 3:
        return xy
    return shapely.get_coordinates(shapely.simplify(shapely.linestrings(xy), tolerance_m, preserve_topology=False))


def _project(line: shapely.LineString, xy: FloatArray) -> FloatArray:
    return shapely.line_locate_point(line, shapely.points(xy))


def replace_splice(city_xy: FloatArray, scene_xy: FloatArray, simplify_m: float) -> FloatArray:
    """GlobalMapNet's splice by projection; returns the new city polyline."""
    closed = len(city_xy) > 3 and np.allclose(city_xy[0], city_xy[-1])
    local = simplify_line(scene_xy, simplify_m)
    city = simplify_line(city_xy, simplify_m)
    line = shapely.linestrings(city)
    s = _project(line, local)
    if s[0] > s[-1]:
        local, s = local[::-1], s[::-1]
    lo, hi = float(s.min()), float(s.max())
    body = city[:-1] if closed else city
    s_city = _project(line, body)
    keep = (s_city < lo) | (s_city > hi)
    first_inside = np.flatnonzero(~keep)
    insert_at = int(first_inside[0]) if len(first_inside) else int(np.searchsorted(s_city, lo))
    before = body[:insert_at][keep[:insert_at]]
    after = body[insert_at:][keep[insert_at:]]
    out = np.concatenate([before, local, after])
    if closed:
        out = np.concatenate([out, out[:1]])
    return simplify_line(out, simplify_m)


def mean_splice(city_xy: FloatArray, city_w: FloatArray, scene_xy: FloatArray, simplify_m: float, reach_m: float
                ) -> tuple[FloatArray, FloatArray]:
    """The scene's line averaged into the city line where it runs along it, then spliced in by
    projection as `replace_splice`: (xy, per-vertex drive weights)."""
    closed = len(city_xy) > 3 and np.allclose(city_xy[0], city_xy[-1])
    city = np.column_stack([city_xy, city_w])
    if simplify_m > 0 and len(city) >= 3:
        city = shapely.get_coordinates(shapely.simplify(shapely.linestrings(city), simplify_m, preserve_topology=False),
                                       include_z=True)
    line = shapely.linestrings(city[:, :2])
    length = float(line.length)
    local = simplify_line(scene_xy, simplify_m)
    s = _project(line, local)
    foot = shapely.get_coordinates(shapely.line_interpolate_point(line, s))
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(city[:, :2], axis=0), axis=1))])
    w = np.interp(s, cum, city[:, 2])
    inner = (s > 1e-9) & (s < length - 1e-9) & (np.linalg.norm(local - foot, axis=1) <= reach_m)
    moved = np.where(inner[:, None], (local + w[:, None] * foot) / (1.0 + w[:, None]), local)
    local = np.column_stack([moved, np.where(inner, w + 1.0, 1.0)])
    if s[0] > s[-1]:
        local, s = local[::-1], s[::-1]
    lo, hi = float(s.min()), float(s.max())
    body = city[:-1] if closed else city
    s_city = _project(line, body[:, :2])
    keep = (s_city < lo) | (s_city > hi)
    first_inside = np.flatnonzero(~keep)
    insert_at = int(first_inside[0]) if len(first_inside) else int(np.searchsorted(s_city, lo))
    out = np.concatenate([body[:insert_at][keep[:insert_at]], local, body[insert_at:][keep[insert_at:]]])
    if closed:
        out = np.concatenate([out, out[:1]])
    if simplify_m > 0 and len(out) >= 3:
        out = shapely.get_coordinates(shapely.simplify(shapely.linestrings(out), simplify_m, preserve_topology=False),
                                      include_z=True)
    return out[:, :2], out[:, 2]


def average_splice(city_xy: FloatArray, city_w: FloatArray, scene_xy: FloatArray, simplify_m: float
                   ) -> tuple[FloatArray, FloatArray]:
    """Running-mean stitch of the scene's line into the city line: (xy, per-vertex weights)."""
    merged = stitch(np.column_stack([city_xy, city_w]), np.column_stack([scene_xy, np.ones(len(scene_xy))]), _STITCH)
    if merged is None:
        xy = replace_splice(city_xy, scene_xy, simplify_m)
        return xy, np.full(len(xy), float(np.max(city_w)))
    merged = tidy(merged, simplify_m)
    return merged[:, :2], merged[:, 2]


def _ring(xy: FloatArray, n_points: int | None) -> FloatArray:
    """A closed ring, counter-clockwise, resampled to n_points + 1 points (None: as it is)."""
    if not shapely.Polygon(xy).exterior.is_ccw:
        xy = xy[::-1]
    return xy if n_points is None else resample_polyline(xy, n_points + 1)


def average_rings(city_xy: FloatArray, city_weight: float, scene_xy: FloatArray) -> FloatArray:
    """The two rings averaged vertex by vertex after the best cyclic alignment (closed result).
    Rings of as many vertices are averaged as they are (corners kept), others after resampling
    both to RING_POINTS."""
    same = len(city_xy) == len(scene_xy)
    a = _ring(city_xy, None if same else RING_POINTS)[:-1]
    b = _ring(scene_xy, None if same else RING_POINTS)[:-1]
    shifts = np.stack([np.roll(b, -k, axis=0) for k in range(len(b))])  # (K, K, 2)
    best = int(np.argmin(((shifts - a[None]) ** 2).sum(axis=(1, 2))))
    mean = (city_weight * a + shifts[best]) / (city_weight + 1.0)
    return np.concatenate([mean, mean[:1]])


def fused_score(city_score: float, scene_score: float, new_xy: FloatArray, scene_xy: FloatArray,
                mode: str = "length") -> float:
    """The spliced element's score: GlobalMapNet's length-weighted mean ("length") or the noisy-or
    of the drives' scores ("evidence")."""
    if mode == "evidence":
        return 1.0 - (1.0 - city_score) * (1.0 - scene_score)
    scene_length = max(polyline_length(scene_xy), 1e-9)
    total = max(polyline_length(new_xy), scene_length)
    return (city_score * (total - scene_length) + scene_score * scene_length) / total
