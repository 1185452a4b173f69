"""The synthetic world and its drives as inputs of the nuScenes writer (`nuscenes_writer`).

Map layers: road segments = the world's surface patches (intersection flag kept), lanes = lane
segments (centre line and connectivity), drivable area = their union, ped crossings, walkways =
the sidewalk band, road dividers = centre lines between directions, lane dividers = lines between
same-direction lanes (with their paint as the segment type). Scenes: 2 Hz keyframes of a drive at
the LIDAR_TOP time, each camera at its own exposure time a few milliseconds later or earlier.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from histrackmap.synthetic.elements import DividerKind, MarkType
from histrackmap.synthetic.nuscenes_writer import (
    CAMERA_CHANNELS, CameraImageRequest, EgoPose, Lane, MapLine, MapPolygon, NuScenesMapGeometry,
    NuScenesSceneSpec, RoadSegment,
)
from histrackmap.synthetic.paint import PaintMap
from histrackmap.synthetic.render import RenderConfig, RenderStyle, SceneRenderer
from histrackmap.synthetic.rig import matrix_to_quat_wxyz, nuscenes_cameras
from histrackmap.synthetic.route import Drive
from histrackmap.synthetic.world import World

KEYFRAME_PERIOD_US = 500_000
# exposure time of each camera after the LIDAR_TOP keyframe time (the real rig fires as the LiDAR sweeps past)
CAMERA_OFFSETS_US = {"CAM_FRONT": 2_150, "CAM_FRONT_RIGHT": 4_310, "CAM_FRONT_LEFT": -1_720, "CAM_BACK": 7_830,
                     "CAM_BACK_LEFT": -5_240, "CAM_BACK_RIGHT": 6_090}
_SEGMENT_TYPES = {MarkType.DASHED_WHITE: "SINGLE_DASHED_WHITE", MarkType.SOLID_WHITE: "SINGLE_SOLID_WHITE",
                  MarkType.DASHED_YELLOW: "SINGLE_DASHED_YELLOW", MarkType.SOLID_YELLOW: "SINGLE_SOLID_YELLOW",
                  MarkType.DOUBLE_SOLID_YELLOW: "DOUBLE_SOLID_YELLOW", MarkType.NONE: "NIL"}


def _polygons(geometry) -> list[MapPolygon]:  # noqa: ANN001 - shapely (Multi)Polygon
    parts = [geometry] if geometry.geom_type == "Polygon" else [g for g in geometry.geoms if g.geom_type == "Polygon"]
    return [MapPolygon(np.asarray(p.exterior.coords)[:, :2], tuple(np.asarray(r.coords)[:, :2] for r in p.interiors))
            for p in parts if p.area > 0.5]


def map_geometry(world: World) -> NuScenesMapGeometry:
    index = {lane.id: i for i, lane in enumerate(world.lanes)}
    lanes = tuple(Lane(MapPolygon(lane.polygon), lane.centerline,
                       incoming=tuple(index[p] for p in lane.predecessors if p in index),
                       outgoing=tuple(index[s] for s in lane.successors if s in index))
                  for lane in world.lanes)
    return NuScenesMapGeometry(
        road_segments=tuple(RoadSegment(MapPolygon(p.polygon), p.is_intersection) for p in world.patches),
        lanes=lanes,
        drivable_areas=tuple(_polygons(world.drivable_area)),
        ped_crossings=tuple(MapPolygon(c.polygon) for c in world.crosswalks),
        walkways=tuple(_polygons(world.sidewalk_area)),
        road_dividers=tuple(MapLine(d.points) for d in world.dividers if d.kind == DividerKind.ROAD),
        lane_dividers=tuple(MapLine(d.points, _SEGMENT_TYPES[d.mark]) for d in world.dividers if d.kind == DividerKind.LANE),
    )


def _ego(timestamp_us: int, pose: np.ndarray) -> EgoPose:
    return EgoPose(int(timestamp_us), tuple(float(v) for v in pose[:3, 3]), tuple(float(v) for v in matrix_to_quat_wxyz(pose[:3, :3])))


def scene_spec(name: str, drive: Drive, start_us: int, n_keyframes: int = 40, description: str = "") -> NuScenesSceneSpec:
    """Keyframes every 0.5 s from `start_us` (drive time 0), with per-camera exposure poses."""
    needed_s = ((n_keyframes - 1) * KEYFRAME_PERIOD_US + max(CAMERA_OFFSETS_US.values())) / 1e6
    if drive.duration_s + 1e-9 < needed_s:
        raise ValueError(f"scene {name}: {n_keyframes} keyframes need a {needed_s:.2f} s drive, got {drive.duration_s:.2f} s")
    k = np.arange(n_keyframes, dtype=np.int64)
    key_us = start_us + k * KEYFRAME_PERIOD_US + ((k * 7_919) % 2_001 - 1_000)  # +-1 ms jitter
    key_us[0] = start_us
    key_poses = drive.poses_at((key_us - start_us) / 1e6)
    keyframes = tuple(_ego(t, p) for t, p in zip(key_us, key_poses))
    camera_egos = []
    for t in key_us:
        times = np.array([t + CAMERA_OFFSETS_US[c] for c in CAMERA_CHANNELS])
        poses = drive.poses_at(np.maximum(times - start_us, 0) / 1e6)
        camera_egos.append(tuple(_ego(ct, p) for ct, p in zip(times, poses)))
    return NuScenesSceneSpec(name=name, keyframes=keyframes, camera_egos=tuple(camera_egos), description=description)


def image_source(paint: PaintMap, rig, styles: dict[str, RenderStyle],  # noqa: ANN001 - nuscenes_rig.CameraRig
                 config: RenderConfig = RenderConfig()) -> Callable[[CameraImageRequest], np.ndarray]:
    """The writer's image callback: one renderer per scene (its own style), kept while in use."""
    cameras = nuscenes_cameras(rig)
    current: dict[str, SceneRenderer] = {}

    def render(request: CameraImageRequest) -> np.ndarray:
        if request.scene_name not in current:
            current.clear()
            current[request.scene_name] = SceneRenderer(paint, cameras, styles[request.scene_name], config)
        seed = int(request.ego.timestamp_us % 2_000_000_011)
        return current[request.scene_name].render(request.camera.channel, request.ego.global_SE3_ego, noise_seed=seed)

    return render
