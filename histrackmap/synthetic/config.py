"""Frozen, self-validating configs of the synthetic world and of one drive through it."""

from __future__ import annotations

from dataclasses import dataclass


def _check_range(name: str, value: tuple[float, float], low: float, high: float) -> None:
    if len(value) != 2 or not (low <= value[0] <= value[1] <= high):
        raise ValueError(f"WorldConfig.{name} must be (min, max) with {low} <= min <= max <= {high}, got {value}")


def _check_probability(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"WorldConfig.{name} must be a probability in [0, 1], got {value}")


@dataclass(frozen=True)
class WorldConfig:
    """A seeded road network on a jittered grid of junctions.

    Grid nodes of degree >= 3 are junctions (T or 4-way; `n_roundabouts` of the interior 4-way ones
    become roundabouts); degree-2 corner nodes are bends of one road. Each road gets its own lane
    counts, lane width, optional median island and optional lane drop.
    """

    seed: int = 0
    grid_shape: tuple[int, int] = (4, 3)  # junction columns x rows
    block_size_m: tuple[float, float] = (130.0, 180.0)
    node_jitter_m: float = 10.0
    lanes_per_direction: tuple[int, int] = (1, 3)
    lane_width_m: tuple[float, float] = (3.2, 3.7)
    p_remove_edge: float = 0.25  # turns 4-way junctions into T junctions
    p_curved_road: float = 0.4
    p_median: float = 0.25
    p_lane_drop: float = 0.35
    n_roundabouts: int = 1
    p_crosswalk: float = 0.85
    sidewalk_width_m: float = 3.0
    origin_m: tuple[float, float] = (400.0, 300.0)  # south-west grid node, global frame

    def __post_init__(self) -> None:
        cols, rows = self.grid_shape
        if min(cols, rows) < 2 or max(cols, rows) < 3:
            raise ValueError(f"WorldConfig.grid_shape must be at least 3x2 (a 2x2 grid has no junction), got {self.grid_shape}")
        low_lanes, high_lanes = self.lanes_per_direction
        if low_lanes < 1:
            raise ValueError(f"WorldConfig.lanes_per_direction needs at least 1 lane per direction, got {self.lanes_per_direction}")
        _check_range("lanes_per_direction", self.lanes_per_direction, 1, 3)
        if int(low_lanes) != low_lanes or int(high_lanes) != high_lanes:
            raise ValueError(f"WorldConfig.lanes_per_direction must be whole numbers, got {self.lanes_per_direction}")
        _check_range("lane_width_m", self.lane_width_m, 2.5, 4.5)
        # the smallest block must hold two junctions, their crosswalks and a bend
        _check_range("block_size_m", self.block_size_m, 110.0, 600.0)
        if not 0.0 <= self.node_jitter_m <= 0.1 * self.block_size_m[0]:
            raise ValueError(f"WorldConfig.node_jitter_m must be in [0, {0.1 * self.block_size_m[0]:g}], got {self.node_jitter_m}")
        for name in ("p_remove_edge", "p_curved_road", "p_median", "p_lane_drop", "p_crosswalk"):
            _check_probability(name, getattr(self, name))
        interior = max(cols - 2, 0) * max(rows - 2, 0)
        if not 0 <= self.n_roundabouts <= interior:
            raise ValueError(f"WorldConfig.n_roundabouts must be in [0, {interior}] (interior nodes of a {cols}x{rows} grid), got {self.n_roundabouts}")
        if not 1.0 <= self.sidewalk_width_m <= 8.0:
            raise ValueError(f"WorldConfig.sidewalk_width_m must be in [1, 8], got {self.sidewalk_width_m}")
        extent = max(cols - 1, rows - 1) * self.block_size_m[1]
        if extent > 2500.0:
            raise ValueError(f"the world would span {extent:.0f} m; keep it under 2500 m (a few square km)")


@dataclass(frozen=True)
class DriveConfig:
    """Ego behaviour on one drive: speeds in m/s, accelerations in m/s^2, durations in s."""

    duration_s: float = 20.0
    cruise_speed_mps: tuple[float, float] = (8.0, 13.5)
    max_speed_mps: float = 15.0
    lateral_accel_mps2: float = 2.2
    accel_mps2: float = 1.5
    decel_mps2: float = 2.5
    p_stop_at_junction: float = 0.3
    stop_duration_s: tuple[float, float] = (1.0, 3.0)
    p_start_stopped: float = 0.15
    p_turn: float = 0.6  # chance to turn (rather than go straight) at a junction with a choice

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError(f"DriveConfig.duration_s must be positive, got {self.duration_s}")
        low, high = self.cruise_speed_mps
        if not 0.5 <= low <= high <= self.max_speed_mps <= 15.0:
            raise ValueError(f"DriveConfig speeds must satisfy 0.5 <= cruise min <= cruise max <= max_speed <= 15 m/s, got cruise {self.cruise_speed_mps}, max {self.max_speed_mps}")
        for name in ("lateral_accel_mps2", "accel_mps2", "decel_mps2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DriveConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("p_stop_at_junction", "p_start_stopped", "p_turn"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"DriveConfig.{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if not 0.0 <= self.stop_duration_s[0] <= self.stop_duration_s[1]:
            raise ValueError(f"DriveConfig.stop_duration_s must be (min, max) with 0 <= min <= max, got {self.stop_duration_s}")
