"""A hand-checkable nuScenes world: one straight road, a crossing, an ego driving along a lane.

Road frame: `s` metres along the road from its start, `t` metres to its left. The road runs from
`origin_xy` at `heading_rad` for `length_m`; it has `2 * lanes_per_direction` lanes of
`lane_width_m`, a road divider at t = 0, lane dividers between same-direction lanes, one road
segment covering all lanes, and a ped crossing spanning the road between `crossing_s_m` and
`crossing_s_m + crossing_width_m`. Each scene's ego drives at constant speed along the centre of
a lane (2 Hz keyframes). Used by the extractor tests (numbers worked out by hand there) and by
`benchmarks/extract.py`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from histrackmap.synthetic.nuscenes_map_writer import Lane, MapLine, MapPolygon, NuScenesMapGeometry, RoadSegment
from histrackmap.synthetic.nuscenes_rig import CameraRig, EgoPose, LidarSpec, yaw_quaternion
from histrackmap.synthetic.nuscenes_writer import NuScenesDatasetSpec, NuScenesSceneSpec

KEYFRAME_PERIOD_US = 500_000  # 2 Hz


@dataclass(frozen=True)
class StraightRoad:
    origin_xy: tuple[float, float] = (100.0, 100.0)
    heading_rad: float = math.radians(30.0)
    length_m: float = 300.0
    lanes_per_direction: int = 2
    lane_width_m: float = 3.5
    crossing_s_m: tuple[float, ...] = (200.0,)
    crossing_width_m: float = 4.0

    def __post_init__(self) -> None:
        if self.lanes_per_direction < 1:
            raise ValueError(f"lanes_per_direction must be >= 1, got {self.lanes_per_direction}")

    @property
    def half_width_m(self) -> float:
        return self.lanes_per_direction * self.lane_width_m

    def to_global(self, s_m: NDArray[np.float64], t_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 2) global points of road coordinates s (along), t (left)."""
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        s_m, t_m = np.broadcast_arrays(np.asarray(s_m, dtype=np.float64), np.asarray(t_m, dtype=np.float64))
        return np.stack([self.origin_xy[0] + c * s_m - s * t_m, self.origin_xy[1] + s * s_m + c * t_m], axis=1)

    def rectangle(self, s0: float, s1: float, t0: float, t1: float) -> MapPolygon:
        return MapPolygon(self.to_global(np.array([s0, s1, s1, s0]), np.array([t0, t0, t1, t1])))

    def geometry(self) -> NuScenesMapGeometry:
        w, n, length = self.lane_width_m, self.lanes_per_direction, self.length_m
        lane_edges = [-n * w + i * w for i in range(2 * n)]
        lanes = tuple(Lane(self.rectangle(0.0, length, t, t + w),
                           centerline_xy=self.to_global(np.array([0.0, length]), np.full(2, t + w / 2)))
                      for t in lane_edges)
        divider_ts = [t for t in lane_edges[1:] if abs(t) > 1e-9]
        return NuScenesMapGeometry(
            road_segments=(RoadSegment(self.rectangle(0.0, length, -n * w, n * w)),),
            lanes=lanes,
            ped_crossings=tuple(self.rectangle(s, s + self.crossing_width_m, -n * w, n * w) for s in self.crossing_s_m),
            road_dividers=(MapLine(self.to_global(np.array([0.0, length]), np.zeros(2)), "DOUBLE_SOLID_YELLOW"),),
            lane_dividers=tuple(MapLine(self.to_global(np.array([0.0, length]), np.full(2, t)), "SINGLE_DASHED_WHITE")
                                for t in divider_ts),
        )

    def scene(self, name: str, *, start_s_m: float, lane_t_m: float, speed_mps: float, n_keyframes: int,
              start_timestamp_us: int, ego_z_m: float = 0.0) -> NuScenesSceneSpec:
        """An ego at t = `lane_t_m` from s = `start_s_m`; negative speed drives towards the road's start."""
        k = np.arange(n_keyframes)
        xy = self.to_global(start_s_m + speed_mps * 0.5 * k, np.full(n_keyframes, lane_t_m))
        yaw = self.heading_rad + (math.pi if speed_mps < 0 else 0.0)
        poses = tuple(EgoPose(start_timestamp_us + KEYFRAME_PERIOD_US * int(i), (float(x), float(y), ego_z_m),
                              yaw_quaternion(yaw)) for i, (x, y) in zip(k, xy))
        return NuScenesSceneSpec(name, poses, description=f"straight road, ego at t={lane_t_m} m")


def level_lidar_rig(width: int = 160, height: int = 90) -> CameraRig:
    """The nuScenes camera layout with an untilted LIDAR_TOP: 0.94 m ahead, 1.84 m up, exactly -90 deg yaw."""
    return CameraRig.nuscenes_default(width, height, lidar=LidarSpec((0.94, 0.0, 1.84), yaw_quaternion(-math.pi / 2)))


def straight_road_dataset(road: StraightRoad, scenes: tuple[NuScenesSceneSpec, ...], *, rig: CameraRig | None = None,
                          location: str = "singapore-onenorth", version: str = "v1.0-mini") -> NuScenesDatasetSpec:
    return NuScenesDatasetSpec(location, road.geometry(), scenes, rig or level_lidar_rig(), version)
