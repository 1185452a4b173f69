"""Argoverse 2 extractor: list a split's logs, extract one log's keyframes and map GT (docs/data.md).

AV2 dataroot = the folder holding `sensor/{train,val,test}/<log_id>/`. Splits:
- `train`, `val`, `test`: the logs in that official folder;
- `newsplit_train`, `newsplit_val`: the logs of StreamMapNet's geographically disjoint lists
  (`data_specs.splits.av2_newsplit`) found in any of the three folders;
- `oldsplit_val`: the logs of MapTR's val frame list (`data_specs.splits.av2_oldsplit_val_frames`),
  whose exact keyframes it uses.

Local frame = the ego frame at the keyframe's LiDAR sweep, so `local2global = ego2global =
city_SE3_ego`; `location` is the city (from the map file name).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from shapely.errors import GEOSException

from data_specs import splits
from histrackmap.datasets.av2_log import (
    EXTRINSICS_FILE, INTRINSICS_FILE, POSE_FILE, SPLIT_FOLDERS, Av2Camera, Av2Log, Keyframes, select_keyframes,
)
from histrackmap.datasets.av2_map import Av2LogMap, FrameElements
from histrackmap.datasets.base import (
    DatasetError, ExtractConfig, ExtractedScene, SceneInfo, frames_table, gt_instances_table,
)
from histrackmap.datasets.validate import Where, av2_lane_repairs, check_av2_map, check_poses_on_drivable_area, \
    merge_repairs
from histrackmap.types import MapClass

logger = logging.getLogger(__name__)

DATASET = "av2"


def list_scenes(dataroot: Path, split: str, config: ExtractConfig = ExtractConfig()) -> list[SceneInfo]:
    """The logs of `split` found under `dataroot`, sorted by log id.

    A log that cannot be read far enough to count its keyframes is still listed (n_frames 0, a
    warning logged): `extract_scene` then raises its `DatasetError`.
    """
    logs = find_logs(Path(dataroot), split)
    return [_scene_info(log, split, config) for log in logs]


def extract_scene(dataroot: Path, scene: SceneInfo, split: str,
                  config: ExtractConfig = ExtractConfig()) -> ExtractedScene:
    """`frames` and `gt_instances` of one log (gt_track_id null). Bad input, bad map geometry
    included (`validate.check_av2_map`): `DatasetError`."""
    log = locate_log(Path(dataroot), scene.scene_id, split)
    keyframes = _keyframes(log, split, config)
    city_SE3_ego = log.city_SE3_ego(keyframes.timestamps_ns)
    cameras = log.ring_cameras()
    location = log.city_name()
    static_map = log.load_map()
    where = Where(log.map_path(), log.log_id)
    repairs = check_av2_map(static_map, where)
    check_poses_on_drivable_area(city_SE3_ego[:, :2, 3], [shapely.Polygon(np.asarray(a.xyz)[:, :2]) for a in
                                                          static_map.vector_drivable_areas.values()],
                                 Where(log.log_dir / POSE_FILE, log.log_id), "city_SE3_egovehicle")
    log_map = Av2LogMap.from_static_map(static_map)
    repairs = merge_repairs(repairs, av2_lane_repairs(log_map.lane_graph.invalid_polygon_lane_ids, where))
    elements = []
    for ts, pose in zip(keyframes.timestamps_ns.tolist(), city_SE3_ego):
        try:
            elements.append(log_map.extract(pose, config.roi))
        except (GEOSException, ValueError) as error:  # degenerate map geometry
            raise log.error(f"map geometry failed at keyframe {ts} ({type(error).__name__}: {error})",
                            path=log.map_path(), field_name="lane_segments / drivable_areas / "
                            "pedestrian_crossings") from error
    return ExtractedScene(frames=_frames_table(log, keyframes, city_SE3_ego, cameras, location),
                          gt_instances=_gt_table(log.log_id, elements), map_repairs=repairs)


# ---- logs of a split ---------------------------------------------------------------------------
def find_logs(dataroot: Path, split: str) -> list[Av2Log]:
    """The logs of `split` (see the module docstring), sorted by log id."""
    sensor = dataroot / "sensor"
    if split in SPLIT_FOLDERS:
        folder = sensor / split
        if not folder.is_dir():
            raise DatasetError(f"no AV2 split folder for {split!r}", path=folder, field_name="split")
        return [Av2Log(dataroot, split, p.name) for p in sorted(folder.iterdir()) if p.is_dir()]
    wanted = set(_split_log_ids(split))
    present = [f for f in SPLIT_FOLDERS if (sensor / f).is_dir()]
    if not present:
        raise DatasetError("no AV2 split folder (sensor/train, sensor/val or sensor/test)", path=sensor,
                           field_name="split")
    found: dict[str, Av2Log] = {}
    for folder in present:
        for path in sorted((sensor / folder).iterdir()):
            if path.is_dir() and path.name in wanted and path.name not in found:
                found[path.name] = Av2Log(dataroot, folder, path.name)
    return [found[name] for name in sorted(found)]


def locate_log(dataroot: Path, log_id: str, split: str) -> Av2Log:
    folders = (split,) if split in SPLIT_FOLDERS else SPLIT_FOLDERS
    for folder in folders:
        if (dataroot / "sensor" / folder / log_id).is_dir():
            return Av2Log(dataroot, folder, log_id)
    raise DatasetError(f"log not found under sensor/{{{','.join(folders)}}}", path=dataroot / "sensor",
                       scene_id=log_id, field_name="log_id")


def _split_log_ids(split: str) -> tuple[str, ...]:
    if split == "newsplit_train":
        return splits.av2_newsplit("train")
    if split == "newsplit_val":
        return splits.av2_newsplit("val")
    if split == "oldsplit_val":
        return tuple(splits.av2_oldsplit_val_frames())
    raise DatasetError(f"unknown AV2 split {split!r}", field_name="split")


def _keyframes(log: Av2Log, split: str, config: ExtractConfig) -> Keyframes:
    frame_list = None
    if split == "oldsplit_val" or config.oldsplit_frames:
        frame_list = splits.av2_oldsplit_val_frames().get(log.log_id)
        if frame_list is None:
            raise log.error("log not in MapTR's oldsplit val frame list", field_name="log_id")
    return select_keyframes(log, interval=config.av2_interval, camera_sync_ns=config.av2_camera_sync_ns,
                            frame_list_ns=frame_list)


def _scene_info(log: Av2Log, split: str, config: ExtractConfig) -> SceneInfo:
    try:
        location = log.city_name()
    except DatasetError as error:
        logger.warning("%s", error)
        location = ""
    try:
        n_frames = len(_keyframes(log, split, config).timestamps_ns)
    except DatasetError as error:
        logger.warning("%s", error)
        n_frames = 0
    files = [log.relative(POSE_FILE), log.relative(INTRINSICS_FILE), log.relative(EXTRINSICS_FILE),
             log.relative("map")]
    try:
        files.append(log.relative("map", log.map_path().name))
    except DatasetError:
        pass
    files.extend(log.sensor_folders())
    return SceneInfo(dataset=DATASET, scene_id=log.log_id, location=location, n_frames=n_frames, files=tuple(files))


# ---- tables ------------------------------------------------------------------------------------
def _frames_table(log: Av2Log, keyframes: Keyframes, city_SE3_ego: np.ndarray,
                  cameras: tuple[Av2Camera, ...], location: str) -> pa.Table:
    rows = []
    for k in range(len(keyframes.timestamps_ns)):
        rows.append([{
            "name": cam.name,
            "image_path": log.relative("sensors", "cameras", cam.name,
                                       f"{int(keyframes.camera_timestamps_ns[k, c])}.jpg"),
            "width": cam.width,
            "height": cam.height,
            "intrinsics": cam.intrinsics.reshape(-1).tolist(),
            "cam2ego": cam.ego_SE3_cam.reshape(-1).tolist(),
            "timestamp_ns": int(keyframes.camera_timestamps_ns[k, c]),
        } for c, cam in enumerate(cameras)])
    tokens = [f"{log.log_id}_{int(ts)}" for ts in keyframes.timestamps_ns]
    return frames_table(DATASET, log.log_id, location, keyframes.timestamps_ns, tokens, city_SE3_ego, city_SE3_ego,
                        rows)


def _gt_table(log_id: str, elements: list[FrameElements]) -> pa.Table:
    """One row per instance: per frame, ped crossings, then dividers, then boundaries."""
    frame_index, class_id, points = [], [], []
    for k, frame in enumerate(elements):
        for cls, lines in ((MapClass.PED_CROSSING, frame.ped_crossings), (MapClass.DIVIDER, frame.dividers),
                           (MapClass.BOUNDARY, frame.boundaries)):
            for line in lines:
                frame_index.append(k)
                class_id.append(int(cls))
                points.append(line)
    return gt_instances_table(DATASET, log_id, frame_index, class_id, points)
