"""Write a real nuScenes dataroot (v1.0 tables, map expansion, semantic prior, images) from a spec.

The API is frozen dataclasses, validated on construction:

- `NuScenesMapGeometry` (module `nuscenes_map_writer`): polygons of `road_segments` (`RoadSegment`),
  `lanes` (`Lane`, optional centerline and connectivity), `drivable_areas`, `ped_crossings`,
  `walkways` (`MapPolygon`) and lines `road_dividers` / `lane_dividers` (`MapLine`), all in the
  global map frame (metres, coordinates >= 0 like the real canvases).
- `CameraRig` (module `nuscenes_rig`): six `CameraSpec` (CAM_FRONT ... CAM_BACK_RIGHT; size,
  intrinsics, camera -> ego) and a `LidarSpec` for LIDAR_TOP; `CameraRig.nuscenes_default(w, h)`
  is the real layout (LiDAR 0.94 m ahead, 1.84 m up, about -90 deg yaw).
- `NuScenesSceneSpec`: a scene name (use names of the official split you want it listed in, e.g.
  `scene-0103` / `scene-0916` are mini_val and val, `scene-0061` mini_train and train), its 2 Hz
  keyframes as `EgoPose`s (the LIDAR_TOP time = sample timestamp), optionally the ego pose of each
  camera's keyframe exposure (`camera_egos`, one tuple per keyframe in `CAMERA_CHANNELS` order),
  and optional non-key `sweeps` (`NuScenesSweep`: channel + ego pose).
- `NuScenesDatasetSpec`: version folder name, location (one of the four nuScenes maps), the map,
  the scenes and the rig.

`write_nuscenes_dataroot(root, spec, image_source=None)` writes, atomically (a temporary folder
beside `root`, renamed into place):
`<version>/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,
sample_annotation,sample_data,scene,sensor,visibility}.json`, `maps/expansion/<location>.json`,
`maps/<token>.png`, `samples/<channel>/...jpg|.pcd.bin`, `sweeps/<channel>/...`. Camera images come
from `image_source(CameraImageRequest) -> (height, width, 3) uint8 RGB`, or are uniform grey
placeholders; LiDAR files are a small ring of ground points (float32 x, y, z, intensity, ring).
There are no box annotations (instance / sample_annotation are empty). The same spec gives the
same bytes. `nuscenes.NuScenes(version, root)` and `NuScenesMap(root, location)` load the result.
With `workers` > 1 the camera images are rendered in that many forked processes, one scene at a
time each (a scene's images in the same order as with one process, so the same bytes).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from histrackmap.fileio import atomic_folder
from histrackmap.synthetic.nuscenes_map_writer import (
    LOCATIONS,
    Lane,
    MapLine,
    MapPolygon,
    NuScenesMapGeometry,
    RoadSegment,
    write_map_files,
)
from histrackmap.synthetic.nuscenes_rig import (
    CAMERA_CHANNELS,
    LIDAR_CHANNEL,
    CameraRig,
    CameraSpec,
    EgoPose,
    LidarSpec,
)

__all__ = [
    "CAMERA_CHANNELS", "LIDAR_CHANNEL", "LOCATIONS", "CameraImageRequest", "CameraRig", "CameraSpec", "EgoPose",
    "Lane", "LidarSpec", "MapLine", "MapPolygon", "NuScenesDatasetSpec", "NuScenesMapGeometry",
    "NuScenesSceneSpec", "NuScenesSweep", "RoadSegment", "TABLE_NAMES", "write_nuscenes_dataroot",
]

TABLE_NAMES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
               "sample_annotation", "sample_data", "scene", "sensor", "visibility")
_CATEGORIES = (
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair", "human.pedestrian.stroller",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.construction_worker",
    "animal", "vehicle.car", "vehicle.motorcycle", "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid",
    "vehicle.truck", "vehicle.construction", "vehicle.emergency.ambulance", "vehicle.emergency.police",
    "vehicle.trailer", "movable_object.barrier", "movable_object.trafficcone", "movable_object.pushable_pullable",
    "movable_object.debris", "static_object.bicycle_rack",
)
_ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
               "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
_VISIBILITY = (("1", "v0-40", 0, 40), ("2", "v40-60", 40, 60), ("3", "v60-80", 60, 80), ("4", "v80-100", 80, 100))
_UTC_OFFSET_H = {"boston-seaport": -4}  # the Singapore maps are UTC+8
_JPEG_QUALITY = 90


@dataclass(frozen=True)
class NuScenesSweep:
    """A non-key sample_data of one channel (camera or LIDAR_TOP) at the ego pose's time."""

    channel: str
    ego: EgoPose

    def __post_init__(self) -> None:
        if self.channel not in (*CAMERA_CHANNELS, LIDAR_CHANNEL):
            raise ValueError(f"unknown sweep channel {self.channel!r}")


@dataclass(frozen=True)
class NuScenesSceneSpec:
    """One scene: name, 2 Hz keyframe ego poses, optional per-camera keyframe poses and sweeps."""

    name: str
    keyframes: tuple[EgoPose, ...]
    camera_egos: tuple[tuple[EgoPose, ...], ...] = ()
    sweeps: tuple[NuScenesSweep, ...] = ()
    description: str = ""
    log_name: str = ""  # scenes with the same non-empty log_name share one log record

    def __post_init__(self) -> None:
        object.__setattr__(self, "keyframes", tuple(self.keyframes))
        object.__setattr__(self, "camera_egos", tuple(tuple(c) for c in self.camera_egos))
        object.__setattr__(self, "sweeps", tuple(self.sweeps))
        if not self.name:
            raise ValueError("a scene needs a name (e.g. 'scene-0103')")
        if not self.keyframes:
            raise ValueError(f"scene {self.name}: no keyframes")
        times = np.array([k.timestamp_us for k in self.keyframes])
        if np.any(np.diff(times) <= 0):
            raise ValueError(f"scene {self.name}: keyframe timestamps must increase strictly")
        if self.camera_egos:
            if len(self.camera_egos) != len(self.keyframes) or any(len(c) != len(CAMERA_CHANNELS) for c in self.camera_egos):
                raise ValueError(f"scene {self.name}: camera_egos needs one pose per camera "
                                 f"({len(CAMERA_CHANNELS)}) for each of the {len(self.keyframes)} keyframes")

    def channel_poses(self, channel: str) -> list[tuple[EgoPose, bool, int]]:
        """(ego pose, is_key_frame, keyframe index or -1) of one channel, in time order."""
        if channel == LIDAR_CHANNEL or not self.camera_egos:
            key = [(pose, True, i) for i, pose in enumerate(self.keyframes)]
        else:
            column = CAMERA_CHANNELS.index(channel)
            key = [(poses[column], True, i) for i, poses in enumerate(self.camera_egos)]
        sweeps = [(s.ego, False, -1) for s in self.sweeps if s.channel == channel]
        poses = sorted(key + sweeps, key=lambda item: item[0].timestamp_us)
        stamps = np.array([p.timestamp_us for p, _, _ in poses])
        if np.any(np.diff(stamps) <= 0):
            raise ValueError(f"scene {self.name}: two {channel} sample_data at the same timestamp")
        return poses


@dataclass(frozen=True)
class NuScenesDatasetSpec:
    location: str
    map_geometry: NuScenesMapGeometry
    scenes: tuple[NuScenesSceneSpec, ...]
    rig: CameraRig = CameraRig.nuscenes_default()
    version: str = "v1.0-mini"

    def __post_init__(self) -> None:
        object.__setattr__(self, "scenes", tuple(self.scenes))
        if self.location not in LOCATIONS:
            raise ValueError(f"unknown nuScenes location {self.location!r} (known: {', '.join(LOCATIONS)})")
        if not self.version.startswith("v1.0-") or "/" in self.version:
            raise ValueError(f"version must be a folder name like 'v1.0-mini', got {self.version!r}")
        names = [s.name for s in self.scenes]
        if len(set(names)) != len(names):
            raise ValueError(f"scene names must be unique, got {names}")


@dataclass(frozen=True)
class CameraImageRequest:
    """What `image_source` is asked to render: one camera at one ego pose."""

    scene_name: str
    keyframe_index: int  # -1 for a sweep
    camera: CameraSpec
    ego: EgoPose
    is_key_frame: bool


ImageSource = Callable[[CameraImageRequest], NDArray[np.uint8]]


def _token(key: str) -> str:
    return hashlib.md5(key.encode()).hexdigest()  # noqa: S324 - a deterministic id, not security


def _logfile(vehicle: str, location: str, first_timestamp_us: int) -> tuple[str, str]:
    offset_h = _UTC_OFFSET_H.get(location, 8)
    local = dt.datetime.fromtimestamp(first_timestamp_us / 1e6, tz=dt.timezone(dt.timedelta(hours=offset_h)))
    sign = "+" if offset_h >= 0 else "-"
    return f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{sign}{abs(offset_h):02d}00", f"{local:%Y-%m-%d}"


def _encode_jpeg(rgb: NDArray[np.uint8], camera: CameraSpec, request: CameraImageRequest) -> bytes:
    rgb = np.asarray(rgb)
    if rgb.shape != (camera.height, camera.width, 3) or rgb.dtype != np.uint8:
        raise ValueError(f"image_source for {request.scene_name} {camera.channel} at {request.ego.timestamp_us} us "
                         f"returned {rgb.dtype} {rgb.shape}, expected uint8 {(camera.height, camera.width, 3)}")
    ok, buffer = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
    if not ok:
        raise RuntimeError(f"JPEG encoding failed for {camera.channel}")
    return buffer.tobytes()


def _lidar_placeholder(lidar: LidarSpec) -> bytes:
    """64 ground points on a 10 m ring around the sensor: x, y, z, intensity, ring index (float32)."""
    angles = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    points = np.stack([10.0 * np.cos(angles), 10.0 * np.sin(angles), np.full(64, -lidar.translation_m[2]),
                       np.full(64, 10.0), np.zeros(64)], axis=1)
    return points.astype(np.float32).tobytes()


class _Tables:
    def __init__(self) -> None:
        self.rows: dict[str, list[dict]] = {name: [] for name in TABLE_NAMES}

    def add(self, table: str, record: dict) -> dict:
        self.rows[table].append(record)
        return record

    def write(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for name in TABLE_NAMES:
            text = json.dumps(self.rows[name], indent=0, allow_nan=False)
            (folder / f"{name}.json").write_text(text + "\n")


def _static_tables(tables: _Tables) -> None:
    for name in _CATEGORIES:
        tables.add("category", {"token": _token(f"category/{name}"), "name": name,
                                "description": f"{name.replace('.', ' ').replace('_', ' ')} (synthetic data)"})
    for name in _ATTRIBUTES:
        tables.add("attribute", {"token": _token(f"attribute/{name}"), "name": name,
                                 "description": f"{name.replace('.', ' ').replace('_', ' ')} (synthetic data)"})
    for token, level, low, high in _VISIBILITY:
        tables.add("visibility", {"description": f"visibility of whole object is between {low} and {high}%",
                                  "token": token, "level": level})


def _sensor_tables(tables: _Tables, rig: CameraRig, log_token: str) -> dict[str, str]:
    """Sensor records (once) and this log's calibrated_sensor records; channel -> calibrated token."""
    calibrated = {}
    for camera in rig.cameras:
        sensor = _token(f"sensor/{camera.channel}")
        calibrated[camera.channel] = _token(f"calibrated_sensor/{log_token}/{camera.channel}")
        tables.add("calibrated_sensor", {"token": calibrated[camera.channel], "sensor_token": sensor,
                                         "translation": list(camera.translation_m), "rotation": list(camera.rotation_wxyz),
                                         "camera_intrinsic": camera.K.tolist()})
    sensor = _token(f"sensor/{LIDAR_CHANNEL}")
    calibrated[LIDAR_CHANNEL] = _token(f"calibrated_sensor/{log_token}/{LIDAR_CHANNEL}")
    tables.add("calibrated_sensor", {"token": calibrated[LIDAR_CHANNEL], "sensor_token": sensor,
                                     "translation": list(rig.lidar.translation_m),
                                     "rotation": list(rig.lidar.rotation_wxyz), "camera_intrinsic": []})
    return calibrated


class _SceneWriter:
    def __init__(self, folder: Path, spec: NuScenesDatasetSpec, tables: _Tables, image_source: ImageSource | None,
                 defer_images: bool = False):
        self.folder, self.spec, self.tables, self.image_source = folder, spec, tables, image_source
        self.deferred: list[tuple[Path, CameraImageRequest]] | None = [] if defer_images else None
        self.placeholder_jpeg: dict[tuple[int, int], bytes] = {}
        self.lidar_bytes = _lidar_placeholder(spec.rig.lidar)
        self.filenames: set[str] = set()
        self.logs: dict[str, tuple[str, str, dict[str, str]]] = {}  # log key -> (token, logfile, calibrated)

    def log_for(self, scene: NuScenesSceneSpec) -> tuple[str, str, dict[str, str]]:
        key = scene.log_name or f"scene/{scene.name}"
        if key not in self.logs:
            logfile, date = _logfile(self.spec.rig.vehicle, self.spec.location, scene.keyframes[0].timestamp_us)
            if scene.log_name:
                logfile = scene.log_name
            token = _token(f"log/{key}")
            self.tables.add("log", {"token": token, "logfile": logfile, "vehicle": self.spec.rig.vehicle,
                                    "date_captured": date, "location": self.spec.location})
            self.logs[key] = (token, logfile, _sensor_tables(self.tables, self.spec.rig, token))
        return self.logs[key]

    def write_scene(self, scene: NuScenesSceneSpec) -> None:
        log_token, logfile, calibrated = self.log_for(scene)
        scene_token = _token(f"scene/{scene.name}")
        sample_tokens = [_token(f"sample/{scene.name}/{i}") for i in range(len(scene.keyframes))]
        for i, (token, pose) in enumerate(zip(sample_tokens, scene.keyframes)):
            self.tables.add("sample", {"token": token, "timestamp": pose.timestamp_us,
                                       "prev": sample_tokens[i - 1] if i > 0 else "",
                                       "next": sample_tokens[i + 1] if i + 1 < len(sample_tokens) else "",
                                       "scene_token": scene_token})
        self.tables.add("scene", {"token": scene_token, "log_token": log_token, "nbr_samples": len(sample_tokens),
                                  "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                                  "name": scene.name, "description": scene.description})
        key_times = np.array([k.timestamp_us for k in scene.keyframes])
        for channel in (*CAMERA_CHANNELS, LIDAR_CHANNEL):
            self.write_channel(scene, channel, logfile, calibrated[channel], sample_tokens, key_times)

    def write_channel(self, scene: NuScenesSceneSpec, channel: str, logfile: str, calibrated_token: str,
                      sample_tokens: list[str], key_times: NDArray[np.int64]) -> None:
        poses = scene.channel_poses(channel)
        tokens = [_token(f"sample_data/{scene.name}/{channel}/{p.timestamp_us}") for p, _, _ in poses]
        camera = None if channel == LIDAR_CHANNEL else self.spec.rig.camera(channel)
        extension = "pcd.bin" if camera is None else "jpg"
        for i, ((pose, is_key, key_index), token) in enumerate(zip(poses, tokens)):
            if is_key:
                sample_token = sample_tokens[key_index]
            else:  # a sweep belongs to the next keyframe (the last one after the scene's end)
                sample_token = sample_tokens[min(int(np.searchsorted(key_times, pose.timestamp_us)), len(sample_tokens) - 1)]
            filename = f"{'samples' if is_key else 'sweeps'}/{channel}/{logfile}__{channel}__{pose.timestamp_us}.{extension}"
            if filename in self.filenames:
                raise ValueError(f"scene {scene.name}: file name {filename} used twice (same log and timestamp)")
            self.filenames.add(filename)
            ego_token = _token(f"ego_pose/{scene.name}/{channel}/{pose.timestamp_us}")
            self.tables.add("ego_pose", {"token": ego_token, "timestamp": pose.timestamp_us,
                                         "rotation": list(pose.rotation_wxyz), "translation": list(pose.translation_m)})
            self.tables.add("sample_data", {
                "token": token, "sample_token": sample_token, "ego_pose_token": ego_token,
                "calibrated_sensor_token": calibrated_token, "timestamp": pose.timestamp_us,
                "fileformat": "pcd" if camera is None else "jpg", "is_key_frame": is_key,
                "height": 0 if camera is None else camera.height, "width": 0 if camera is None else camera.width,
                "filename": filename, "prev": tokens[i - 1] if i > 0 else "",
                "next": tokens[i + 1] if i + 1 < len(tokens) else ""})
            path = self.folder / filename
            path.parent.mkdir(parents=True, exist_ok=True)
            if camera is not None and self.deferred is not None:
                self.deferred.append((path, CameraImageRequest(scene.name, key_index, camera, pose, is_key)))
                continue
            path.write_bytes(self.lidar_bytes if camera is None else self.image_bytes(scene, camera, pose, is_key, key_index))

    def image_bytes(self, scene: NuScenesSceneSpec, camera: CameraSpec, pose: EgoPose, is_key: bool, key_index: int) -> bytes:
        if self.image_source is None:
            size = (camera.width, camera.height)
            if size not in self.placeholder_jpeg:
                grey = np.full((camera.height, camera.width, 3), 128, dtype=np.uint8)
                request = CameraImageRequest(scene.name, key_index, camera, pose, is_key)
                self.placeholder_jpeg[size] = _encode_jpeg(grey, camera, request)
            return self.placeholder_jpeg[size]
        request = CameraImageRequest(scene.name, key_index, camera, pose, is_key)
        return _encode_jpeg(self.image_source(request), camera, request)


_FORKED_SOURCE: ImageSource | None = None
"""The image source of the running `write_nuscenes_dataroot`, inherited by its forked workers
(an image source is usually a closure, which does not pickle)."""


def _write_images(jobs: list[tuple[Path, CameraImageRequest]]) -> int:
    cv2.setNumThreads(1)
    for path, request in jobs:
        path.write_bytes(_encode_jpeg(_FORKED_SOURCE(request), request.camera, request))
    return len(jobs)


def _render_deferred(jobs: list[tuple[Path, CameraImageRequest]], image_source: ImageSource, workers: int) -> None:
    global _FORKED_SOURCE
    by_scene: dict[str, list[tuple[Path, CameraImageRequest]]] = {}
    for job in jobs:
        by_scene.setdefault(job[1].scene_name, []).append(job)
    _FORKED_SOURCE = image_source
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork")) as pool:
            list(pool.map(_write_images, by_scene.values()))
    finally:
        _FORKED_SOURCE = None


def write_nuscenes_dataroot(root: Path, spec: NuScenesDatasetSpec, *, image_source: ImageSource | None = None,
                            overwrite: bool = False, workers: int = 1) -> Path:
    """Write the dataroot of `spec` at `root` (atomically); returns `root`.

    An existing `root` is replaced only with `overwrite=True` (else FileExistsError). `workers` > 1
    renders the images in that many forked processes (not from a daemonic process, e.g. a Dask worker).
    """
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists (pass overwrite=True to replace it)")
    with atomic_folder(root) as staging:
        tables = _Tables()
        _static_tables(tables)
        for channel, modality in [(c, "camera") for c in CAMERA_CHANNELS] + [(LIDAR_CHANNEL, "lidar")]:
            tables.add("sensor", {"token": _token(f"sensor/{channel}"), "channel": channel, "modality": modality})
        parallel = image_source is not None and workers > 1 and len(spec.scenes) > 1 \
            and not multiprocessing.current_process().daemon
        writer = _SceneWriter(staging, spec, tables, image_source, defer_images=parallel)
        for scene in spec.scenes:
            writer.write_scene(scene)
        if writer.deferred:
            _render_deferred(writer.deferred, image_source, workers)
        prior_filename = f"maps/{_token(f'map/{spec.location}')}.png"
        tables.add("map", {"category": "semantic_prior", "token": _token(f"map/{spec.location}"),
                           "filename": prior_filename, "log_tokens": [token for token, _, _ in writer.logs.values()]})
        tables.write(staging / spec.version)
        write_map_files(staging, spec.map_geometry, spec.location, prior_filename)
    return root
