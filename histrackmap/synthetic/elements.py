"""The synthetic world's vector map elements (global frame, metres, z = 0 ground).

Both dataset writers and the renderer read only these records. Field names follow AV2's map
schema where one exists (lane segments with left/right boundaries, neighbours, successors,
predecessors, intersection flag and lane mark types; pedestrian crossings as two edges).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class MarkType(str, enum.Enum):
    """Paint of a lane boundary; values are AV2's `LaneMarkType` names."""

    DASHED_WHITE = "DASHED_WHITE"
    SOLID_WHITE = "SOLID_WHITE"
    DASHED_YELLOW = "DASHED_YELLOW"
    SOLID_YELLOW = "SOLID_YELLOW"
    DOUBLE_SOLID_YELLOW = "DOUBLE_SOLID_YELLOW"
    NONE = "NONE"


class DividerKind(str, enum.Enum):
    """nuScenes layer of a divider: between directions (road) or between same-direction lanes."""

    ROAD = "road_divider"
    LANE = "lane_divider"


@dataclass(frozen=True, eq=False)
class LaneSegment:
    """One lane segment. Boundaries run in the direction of travel; `block_id` is the road or
    junction it lies on (a nuScenes road segment)."""

    id: int
    left_boundary: FloatArray
    right_boundary: FloatArray
    centerline: FloatArray
    left_mark: MarkType
    right_mark: MarkType
    left_neighbor_id: int | None
    right_neighbor_id: int | None
    predecessors: tuple[int, ...]
    successors: tuple[int, ...]
    is_intersection: bool
    block_id: int

    @property
    def polygon(self) -> FloatArray:
        """Exterior ring (left boundary then the reversed right boundary), not closed."""
        return np.concatenate([self.left_boundary, self.right_boundary[::-1]], axis=0)


@dataclass(frozen=True, eq=False)
class DividerLine:
    """A painted (or, for AV2, implied) line between two lanes.

    `paint_intervals_s` are the arc-length intervals along `points` that carry paint (dashes, and
    no paint over crosswalks); the renderer paints exactly these.
    """

    id: int
    points: FloatArray
    mark: MarkType
    kind: DividerKind
    road_id: int
    paint_intervals_s: FloatArray  # (K, 2)


@dataclass(frozen=True, eq=False)
class Crosswalk:
    """Pedestrian crossing: `edge1` and `edge2` are its two long sides, running the same way."""

    id: int
    edge1: FloatArray  # (2, 2)
    edge2: FloatArray  # (2, 2)
    road_id: int

    @property
    def polygon(self) -> FloatArray:
        """Ring edge1[0], edge1[1], edge2[1], edge2[0] (not closed), as AV2's `polygon`."""
        return np.array([self.edge1[0], self.edge1[1], self.edge2[1], self.edge2[0]])


@dataclass(frozen=True, eq=False)
class DrivablePatch:
    """A simple polygon of road surface (AV2 drivable area, nuScenes road segment)."""

    id: int
    polygon: FloatArray  # (N, 2) exterior, not closed, counter-clockwise
    is_intersection: bool
    block_id: int


@dataclass(frozen=True, eq=False)
class StopLine:
    """A painted stop line across the incoming lanes of a junction arm."""

    id: int
    points: FloatArray  # (2, 2)
    block_id: int
