"""Ego drives: a route along lane centre lines and a speed profile over it.

The route is a random walk over lane successors (never into a lane that only leads to a dead end,
such as a dropped lane), turning at junctions with probability `p_turn`. Speeds respect the
cruise speed, a lateral acceleration limit on curves, acceleration / braking limits, and optional
stops at junction entries, so the ego slows, stops, turns and drives on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from histrackmap.geometry.polyline import polyline_length
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.synthetic.config import DriveConfig
from histrackmap.synthetic.elements import FloatArray
from histrackmap.synthetic.paths import arc_lengths
from histrackmap.synthetic.world import World

STEP_M = 0.5


def _alive_lanes(world: World) -> set[int]:
    """Lanes from which a walk can go on forever (prunes dead ends and lanes leading only to them)."""
    alive = {lane.id for lane in world.lanes}
    changed = True
    while changed:
        changed = False
        for lane in world.lanes:
            if lane.id in alive and not any(s in alive for s in lane.successors):
                alive.discard(lane.id)
                changed = True
    return alive


def _turn_angle(world: World, lane_id: int) -> float:
    centerline = world.lane_by_id[lane_id].centerline
    d0, d1 = centerline[1] - centerline[0], centerline[-1] - centerline[-2]
    return float(abs(np.angle(np.exp(1j * (np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0]))))))


@dataclass(frozen=True, eq=False)
class Route:
    lane_ids: tuple[int, ...]
    points: FloatArray  # (N, 2) along the lane centre lines
    s: FloatArray  # (N,) arc length
    junction_entries_s: FloatArray  # arc lengths where the route enters a junction

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def pose_xy_yaw(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Positions (N, 2) and headings (N,) at arc lengths `s` (heading continuous at vertices)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length_m)
        xy = np.stack([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], axis=1)
        seg = np.diff(self.points, axis=0)
        seg_heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        vertex_heading = np.concatenate([[seg_heading[0]], (seg_heading[:-1] + seg_heading[1:]) / 2.0, [seg_heading[-1]]])
        return xy, np.interp(s, self.s, vertex_heading)


def plan_route(world: World, length_m: float, rng: np.random.Generator, p_turn: float = 0.6,
               start_lane_id: int | None = None) -> Route:
    """A route of at least `length_m` metres unless the network ends first (then shorter)."""
    alive = _alive_lanes(world)
    if start_lane_id is None:
        starts = sorted(lane.id for lane in world.lanes if lane.id in alive and not lane.is_intersection)
        if not starts:
            raise ValueError("the world has no lane a route can start on")
        start_lane_id = starts[int(rng.integers(len(starts)))]
    elif start_lane_id not in world.lane_by_id:
        raise ValueError(f"unknown start lane id {start_lane_id}")
    lane_ids = [start_lane_id]
    pieces = [world.lane_by_id[start_lane_id].centerline]
    total = polyline_length(pieces[0])
    # start somewhere along the first lane
    start_offset = float(rng.uniform(0.0, 0.6) * total)
    while total - start_offset < length_m:
        lane = world.lane_by_id[lane_ids[-1]]
        options = sorted(s for s in lane.successors if s in alive)
        if not options:
            break
        turns = [s for s in options if _turn_angle(world, s) > np.radians(30)]
        straight = [s for s in options if s not in turns]
        pool = turns if (turns and (not straight or rng.random() < p_turn)) else (straight or options)
        nxt = pool[int(rng.integers(len(pool)))]
        lane_ids.append(nxt)
        piece = world.lane_by_id[nxt].centerline
        pieces.append(piece[1:] if np.allclose(piece[0], pieces[-1][-1], atol=1e-6) else piece)
        total += polyline_length(piece)
    points = np.concatenate(pieces, axis=0)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6])
    points = points[keep]
    s = arc_lengths(points)
    # drop the part of the first lane before the start offset
    xy0 = np.array([np.interp(start_offset, s, points[:, 0]), np.interp(start_offset, s, points[:, 1])])
    after = s > start_offset + 1e-6
    points = np.concatenate([xy0[None], points[after]], axis=0)
    s = np.concatenate([[0.0], s[after] - start_offset])
    entries, cursor = [], -start_offset
    for prev_id, lane_id in zip(lane_ids[:-1], lane_ids[1:]):
        cursor += polyline_length(world.lane_by_id[prev_id].centerline)
        if world.lane_by_id[lane_id].is_intersection and not world.lane_by_id[prev_id].is_intersection and cursor > 0:
            entries.append(cursor)
    return Route(tuple(lane_ids), points, s, np.array(entries))


@dataclass(frozen=True, eq=False)
class Drive:
    """Ego motion over a route: arc length as a piecewise-linear function of time."""

    route: Route
    t_knots_s: FloatArray
    s_knots_m: FloatArray
    duration_s: float

    def s_at(self, times_s: FloatArray) -> FloatArray:
        return np.interp(np.asarray(times_s, dtype=np.float64), self.t_knots_s, self.s_knots_m)

    def speed_at(self, times_s: FloatArray) -> FloatArray:
        dt = np.diff(self.t_knots_s)
        v = np.diff(self.s_knots_m) / dt
        k = np.clip(np.searchsorted(self.t_knots_s, times_s, side="right") - 1, 0, len(v) - 1)
        return v[k]

    def poses_at(self, times_s: FloatArray) -> FloatArray:
        """ego -> global 4x4 poses (N, 4, 4) on the flat ground (z = 0)."""
        xy, yaw = self.route.pose_xy_yaw(self.s_at(times_s))
        return np.stack([se2_matrix(float(h), float(x), float(y)) for (x, y), h in zip(xy, yaw)])


def _speed_limits(route: Route, cruise: float, config: DriveConfig) -> tuple[FloatArray, FloatArray]:
    grid = np.arange(0.0, route.length_m, STEP_M)
    grid = np.append(grid, route.length_m)
    _, heading = route.pose_xy_yaw(grid)
    window = max(1, int(round(3.0 / STEP_M)))
    dheading = np.gradient(heading, grid)
    kernel = np.ones(2 * window + 1) / (2 * window + 1)
    curvature = np.abs(np.convolve(dheading, kernel, mode="same"))
    v_max = np.minimum(cruise, np.sqrt(config.lateral_accel_mps2 / np.maximum(curvature, 1e-6)))
    return grid, v_max


def drive_route(route: Route, config: DriveConfig, rng: np.random.Generator) -> Drive:
    """Speed profile over `route`; ValueError if the route ends before `config.duration_s`."""
    cruise = float(rng.uniform(*config.cruise_speed_mps))
    grid, v = _speed_limits(route, cruise, config)
    stops: dict[int, float] = {}
    for entry in route.junction_entries_s:
        if rng.random() < config.p_stop_at_junction:
            index = int(np.clip(np.searchsorted(grid, entry - 1.5), 0, len(grid) - 1))
            stops[index] = float(rng.uniform(*config.stop_duration_s))
            v[index] = 0.0
    start_dwell = 0.0
    if rng.random() < config.p_start_stopped:
        v[0] = 0.0
        start_dwell = float(rng.uniform(0.5, 2.0))
    else:
        v[0] = min(v[0], cruise * float(rng.uniform(0.6, 1.0)))
    ds = np.diff(grid)
    for i in range(len(ds)):  # acceleration limit
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * config.accel_mps2 * ds[i]))
    for i in range(len(ds) - 1, -1, -1):  # braking limit
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * config.decel_mps2 * ds[i]))
    dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-3)
    t_knots, s_knots, t = [0.0], [0.0], 0.0
    if start_dwell:
        t += start_dwell
        t_knots.append(t), s_knots.append(0.0)
    for i in range(len(ds)):
        t += float(dt[i])
        t_knots.append(t), s_knots.append(float(grid[i + 1]))
        if i + 1 in stops:
            t += stops[i + 1]
            t_knots.append(t), s_knots.append(float(grid[i + 1]))
    if t < config.duration_s:
        raise ValueError(f"a {config.duration_s:g} s scene needs more road than this {route.length_m:.0f} m route "
                         f"(driven in {t:.1f} s)")
    return Drive(route, np.array(t_knots), np.array(s_knots), config.duration_s)


def plan_drive(world: World, config: DriveConfig, rng: np.random.Generator, start_lane_id: int | None = None) -> Drive:
    """Route long enough for the scene at the top speed, then its speed profile."""
    route = plan_route(world, config.duration_s * config.max_speed_mps + 40.0, rng, config.p_turn, start_lane_id)
    return drive_route(route, config, rng)
