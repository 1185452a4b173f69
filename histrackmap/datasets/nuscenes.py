"""nuScenes scenes -> `frames` and `gt_instances` tables, through the real devkit (docs/data.md).

- Dataroot: a folder with one or more `v1.0-*/` table folders, `maps/expansion/<location>.json`
  and the sample files. The version folder is found automatically (`find_version`).
- Keyframes are the scene's samples (2 Hz) in time order; scenes scene-0499, 0502, 0515 and 0517
  are skipped (MapTracker's converter fails on them).
- Splits: `train`, `val`, `mini_train`, `mini_val` are the devkit's lists
  (`nuscenes.utils.splits`), `newsplit_train` / `newsplit_val` StreamMapNet's geographically
  disjoint lists. A split lists the dataroot's scenes whose *name* is in its list, so a generated
  dataroot should use official names (e.g. scene-0103 and scene-0916 are mini_val and val).
- Per keyframe: the LIDAR_TOP sample_data's ego pose and calibration give
  `lidar2global = ego2global @ lidar2ego`; the map is queried at the LiDAR's x, y with the
  LiDAR's yaw (`nuscenes_map.extract_frame`). `local2global` has the LiDAR's x, y, the ego's z and
  the ego's rotation; `ego2global` is the true ego pose. Cameras: the six in MapTracker's order
  with image path (relative to the dataroot), size, intrinsics, cam2ego and timestamp.

The devkit database and each location's map layers are loaded once per process and reused while
their files are unchanged (size and mtime).
"""

from __future__ import annotations

import json
import logging
from functools import lru_cache
from pathlib import Path

import numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes

from data_specs.splits import NUSCENES_SKIPPED_SCENES, nuscenes_newsplit
from histrackmap.datasets.base import (
    SPLITS, DatasetError, ExtractConfig, ExtractedScene, SceneInfo, frames_table, gt_instances_table,
)
from histrackmap.datasets.nuscenes_map import LocationLayers, extract_frame, frame_patch, patch_angle_deg
from histrackmap.datasets.validate import Where, check_poses_near_annotations, count_repairs
from histrackmap.geometry import exact
from histrackmap.geometry.se3 import make_se3

logger = logging.getLogger(__name__)

DATASET = "nuscenes"
CAMERA_ORDER = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
LIDAR = "LIDAR_TOP"
TABLE_NAMES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
               "scene", "sample", "sample_data", "sample_annotation", "map")


def split_scene_names(split: str) -> frozenset[str]:
    """Scene names of a nuScenes split (official devkit lists or the newsplit)."""
    if split not in SPLITS[DATASET]:
        raise DatasetError(f"unknown nuscenes split {split!r} (known: {', '.join(SPLITS[DATASET])})")
    if split.startswith("newsplit_"):
        return frozenset(nuscenes_newsplit()[split.removeprefix("newsplit_")])
    from nuscenes.utils.splits import create_splits_scenes

    return frozenset(create_splits_scenes(verbose=False)[split])


def find_version(dataroot: Path, split: str | None = None) -> str:
    """The `v1.0-*` table folder: v1.0-mini for mini splits when present, else v1.0-trainval, else the only one."""
    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise DatasetError("nuScenes dataroot does not exist or is not a folder", path=dataroot)
    versions = sorted(p.name for p in dataroot.glob("v1.0-*") if (p / "scene.json").is_file())
    if not versions:
        raise DatasetError("no nuScenes table folder (v1.0-*/scene.json) in the dataroot", path=dataroot)
    if split is not None and split.startswith("mini") and "v1.0-mini" in versions:
        return "v1.0-mini"
    if "v1.0-trainval" in versions:
        return "v1.0-trainval"
    if len(versions) > 1:
        logger.warning("%s: several nuScenes versions %s, using %s", dataroot, versions, versions[0])
    return versions[0]


def _stat_key(paths: list[Path]) -> tuple:
    return tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) if p.exists() else (str(p), -1, -1) for p in paths)


def _table_paths(dataroot: Path, version: str) -> list[Path]:
    return [dataroot / version / f"{name}.json" for name in TABLE_NAMES]


class _LoadProblem(Exception):
    """A load failure before the scene is known; re-raised as DatasetError with the scene."""

    def __init__(self, problem: str, path: Path):
        super().__init__(problem)
        self.problem, self.path = problem, path


def load_nuscenes(dataroot: Path, version: str, scene_id: str | None = None) -> NuScenes:
    """The devkit database (cached per process while the table files are unchanged)."""
    dataroot = Path(dataroot).resolve()
    paths = _table_paths(dataroot, version)
    for path in paths:
        if not path.is_file():
            raise DatasetError("nuScenes table file missing", path=path, scene_id=scene_id)
    try:
        return _load_nuscenes_cached(str(dataroot), version, _stat_key(paths))
    except _LoadProblem as error:
        raise DatasetError(error.problem, path=error.path, scene_id=scene_id) from error.__cause__


@lru_cache(maxsize=2)
def _load_nuscenes_cached(dataroot: str, version: str, stat_key: tuple) -> NuScenes:
    try:
        return NuScenes(version=version, dataroot=dataroot, verbose=False)
    except json.JSONDecodeError:
        for path in _table_paths(Path(dataroot), version):
            try:
                json.loads(path.read_text())
            except json.JSONDecodeError as error:
                raise _LoadProblem(f"truncated or invalid JSON table ({error.msg} at line {error.lineno}, "
                                   f"column {error.colno})", path) from None
        raise
    except Exception as error:  # noqa: BLE001 - the devkit raises KeyError / AssertionError / bare Exception
        raise _LoadProblem(f"the nuScenes devkit cannot load the tables ({type(error).__name__}: {error})",
                           Path(dataroot) / version) from error


def load_layers(dataroot: Path, location: str, scene_id: str | None = None) -> LocationLayers:
    """One location's map layers (cached per process while the expansion JSON is unchanged)."""
    path = Path(dataroot).resolve() / "maps" / "expansion" / f"{location}.json"
    if not path.is_file():
        raise DatasetError(f"map expansion file of location {location!r} missing", path=path, scene_id=scene_id,
                           field_name="log.location")
    try:
        return _load_layers_cached(str(path), location, _stat_key([path]))
    except _LoadProblem as error:
        raise DatasetError(error.problem, path=path, scene_id=scene_id) from error.__cause__
    except DatasetError as error:  # bad map geometry (validate): the same error, for this scene
        raise DatasetError(error.problem, path=error.path, scene_id=scene_id, field_name=error.field_name) from error


@lru_cache(maxsize=4)
def _load_layers_cached(path: str, location: str, stat_key: tuple) -> LocationLayers:
    dataroot = Path(path).parents[2]
    try:
        nusc_map = NuScenesMap(dataroot=str(dataroot), map_name=location)
        return LocationLayers.from_map(nusc_map, Where(path))
    except DatasetError:
        raise
    except json.JSONDecodeError as error:
        raise _LoadProblem(f"truncated or invalid map expansion JSON ({error.msg} at line {error.lineno})",
                           Path(path)) from None
    except Exception as error:  # noqa: BLE001 - the devkit raises KeyError / AssertionError / bare Exception
        raise _LoadProblem(f"the devkit cannot load the map ({type(error).__name__}: {error})", Path(path)) from error


def _scene_record(nusc: NuScenes, scene_id: str, dataroot: Path, version: str) -> dict:
    for record in nusc.scene:
        if record["name"] == scene_id:
            return record
    raise DatasetError("scene not in the dataroot's scene table", path=Path(dataroot) / version / "scene.json",
                       scene_id=scene_id, field_name="scene.name")


def _scene_samples(nusc: NuScenes, scene: dict, path: Path) -> list[dict]:
    samples, token, seen = [], scene["first_sample_token"], set()
    while token:
        if token in seen:
            raise DatasetError("sample chain loops", path=path, scene_id=scene["name"], field_name="sample.next")
        seen.add(token)
        try:
            sample = nusc.get("sample", token)
        except KeyError:
            raise DatasetError(f"sample {token} referenced but not in the table", path=path, scene_id=scene["name"],
                               field_name="sample.next") from None
        samples.append(sample)
        token = sample["next"]
    if not samples:
        raise DatasetError("scene has no keyframes (samples)", path=path, scene_id=scene["name"],
                           field_name="scene.first_sample_token")
    return samples


def _pose(record: dict, table: str, path: Path, scene_id: str) -> np.ndarray:
    """4x4 from a nuScenes translation + (w, x, y, z) rotation record; NaN or bad rotation -> DatasetError."""
    for field_name, size in (("translation", 3), ("rotation", 4)):
        value = np.asarray(record.get(field_name, []), dtype=np.float64)
        if value.shape != (size,) or not np.all(np.isfinite(value)):
            raise DatasetError(f"{field_name} {record.get(field_name)!r} of record {record.get('token')} is not "
                               f"{size} finite numbers", path=path, scene_id=scene_id, field_name=f"{table}.{field_name}")
    rotation = np.asarray(record["rotation"], dtype=np.float64)
    norm = float(exact.norm(rotation))
    if abs(norm - 1.0) > 1e-3:
        raise DatasetError(f"rotation of record {record.get('token')} is not a unit quaternion (norm {norm:.6f})",
                           path=path, scene_id=scene_id, field_name=f"{table}.rotation")
    # pyquaternion's rotation matrix (normalised only when |q|^2 is off 1 by 1e-14 or more), as in MapTracker's
    # converter, with the bits of the FMA BLAS kernels on every CPU (`exact`): the same bits of the LiDAR pose
    # give the same patch and so the same crossings at the ROI corners
    return make_se3(exact.quaternion_matrix(rotation), np.asarray(record["translation"], dtype=np.float64))


def list_scenes(dataroot: Path, split: str, config: ExtractConfig = ExtractConfig()) -> list[SceneInfo]:
    """The dataroot's scenes in `split` (skipping MapTracker's four failing scenes), sorted by name."""
    names = split_scene_names(split)
    dataroot = Path(dataroot)
    version = find_version(dataroot, split)
    nusc = load_nuscenes(dataroot, version)
    files = tuple(f"{version}/{name}.json" for name in TABLE_NAMES)  # relative to the dataroot
    scenes = []
    for record in sorted(nusc.scene, key=lambda r: r["name"]):
        if record["name"] not in names or record["name"] in NUSCENES_SKIPPED_SCENES:
            continue
        location = nusc.get("log", record["log_token"])["location"]
        expansion = f"maps/expansion/{location}.json"
        scenes.append(SceneInfo(DATASET, record["name"], location, int(record["nbr_samples"]), files + (expansion,)))
    if not scenes:
        logger.warning("%s: no scene of nuscenes split %s in %s", dataroot, split, version)
    return scenes


def extract_scene(dataroot: Path, scene: SceneInfo, split: str, config: ExtractConfig = ExtractConfig()) -> ExtractedScene:
    """`frames` and `gt_instances` (gt_track_id null) of one scene."""
    split_scene_names(split)  # validates the split name
    dataroot = Path(dataroot)
    scene_id = scene.scene_id
    if scene_id in NUSCENES_SKIPPED_SCENES:
        raise DatasetError("scene is skipped (MapTracker's converter fails on it)", scene_id=scene_id)
    version = find_version(dataroot, split)
    nusc = load_nuscenes(dataroot, version, scene_id)
    tables = dataroot / version
    record = _scene_record(nusc, scene_id, dataroot, version)
    location = nusc.get("log", record["log_token"])["location"]
    layers = load_layers(dataroot, location, scene_id)
    samples = _scene_samples(nusc, record, tables / "sample.json")

    frame_rows: dict[str, list] = {k: [] for k in ("timestamp_ns", "sample_token", "local2global", "ego2global", "cameras")}
    gt_frames, gt_classes, gt_points = [], [], []
    dropped: set[tuple[str, str]] = set()  # the devkit's skips of map elements this scene's patches meet
    calibrations: dict[str, tuple[list[float], list[float]]] = {}
    ego_xy, annotations_xy = [], []  # where the ego is, where its keyframe's objects were annotated
    for frame_index, sample in enumerate(samples):
        if LIDAR not in sample["data"]:
            raise DatasetError(f"sample {sample['token']} has no {LIDAR} keyframe", path=tables / "sample_data.json",
                               scene_id=scene_id, field_name="sample_data.is_key_frame")
        lidar_sd = nusc.get("sample_data", sample["data"][LIDAR])
        global_SE3_ego = _pose(nusc.get("ego_pose", lidar_sd["ego_pose_token"]), "ego_pose", tables / "ego_pose.json", scene_id)
        ego_SE3_lidar = _pose(nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"]), "calibrated_sensor",
                              tables / "calibrated_sensor.json", scene_id)
        global_SE3_lidar = exact.matmul_fma(global_SE3_ego, ego_SE3_lidar)
        ego_xy.append(global_SE3_ego[:2, 3])
        boxes = [nusc.get("sample_annotation", token) for token in sample.get("anns", ())]
        annotations_xy.append(np.array([b["translation"][:2] for b in boxes if b.get("num_lidar_pts", 1) > 0],
                                       dtype=np.float64).reshape(-1, 2))
        global_SE3_local = global_SE3_ego.copy()
        global_SE3_local[:2, 3] = global_SE3_lidar[:2, 3]

        lidar_xy = (float(global_SE3_lidar[0, 3]), float(global_SE3_lidar[1, 3]))
        angle_deg = patch_angle_deg(global_SE3_lidar)
        dropped |= layers.dropped.touching(frame_patch(lidar_xy, angle_deg, config.roi))
        for class_id, points in extract_frame(layers, lidar_xy, angle_deg, config.roi):
            gt_frames.append(frame_index)
            gt_classes.append(int(class_id))
            gt_points.append(points)
        frame_rows["timestamp_ns"].append(int(sample["timestamp"]) * 1000)
        frame_rows["sample_token"].append(sample["token"])
        frame_rows["local2global"].append(global_SE3_local)
        frame_rows["ego2global"].append(global_SE3_ego)
        frame_rows["cameras"].append(_cameras(nusc, sample, tables, scene_id, calibrations))

    check_poses_near_annotations(np.asarray(ego_xy), annotations_xy, Where(tables / "ego_pose.json", scene_id),
                                 "ego_pose.translation")
    if dropped:
        logger.warning("scene %s: its map patches meet %d element(s) of %s that the devkit's rules leave out "
                       "(counted in the report): %s", scene_id, len(dropped), location,
                       ", ".join(f"{kind} {token}" for kind, token in sorted(dropped)))
    # extract_frame yields ped crossings, dividers, boundaries: rows are in frame, then class order
    return ExtractedScene(frames_table(DATASET, scene_id, location, frame_rows["timestamp_ns"],
                                       frame_rows["sample_token"], np.asarray(frame_rows["local2global"]),
                                       np.asarray(frame_rows["ego2global"]), frame_rows["cameras"]),
                          gt_instances_table(DATASET, scene_id, gt_frames, gt_classes, gt_points),
                          map_repairs=count_repairs(dropped))


def _cameras(nusc: NuScenes, sample: dict, tables: Path, scene_id: str,
             calibrations: dict[str, tuple[list[float], list[float]]]) -> list[dict]:
    """The six cameras of a sample; `calibrations` caches (intrinsics, cam2ego) per calibrated_sensor token."""
    cameras = []
    for channel in CAMERA_ORDER:
        if channel not in sample["data"]:
            raise DatasetError(f"sample {sample['token']} has no {channel} keyframe", path=tables / "sample_data.json",
                               scene_id=scene_id, field_name="sample_data.is_key_frame")
        sd = nusc.get("sample_data", sample["data"][channel])
        token = sd["calibrated_sensor_token"]
        if token not in calibrations:
            calibration = nusc.get("calibrated_sensor", token)
            intrinsics = np.asarray(calibration["camera_intrinsic"], dtype=np.float64)
            if intrinsics.shape != (3, 3) or not np.all(np.isfinite(intrinsics)):
                raise DatasetError(f"{channel} camera_intrinsic of record {token} is not a finite 3x3 matrix",
                                   path=tables / "calibrated_sensor.json", scene_id=scene_id,
                                   field_name="calibrated_sensor.camera_intrinsic")
            cam2ego = _pose(calibration, "calibrated_sensor", tables / "calibrated_sensor.json", scene_id)
            calibrations[token] = (intrinsics.reshape(-1).tolist(), cam2ego.reshape(-1).tolist())
        intrinsics_list, cam2ego_list = calibrations[token]
        cameras.append({"name": channel, "image_path": sd["filename"], "width": int(sd["width"]),
                        "height": int(sd["height"]), "intrinsics": intrinsics_list,
                        "cam2ego": cam2ego_list, "timestamp_ns": int(sd["timestamp"]) * 1000})
    return cameras
