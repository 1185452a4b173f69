"""Reading one AV2 sensor log through av2's own readers: files, poses, calibration, keyframes.

Every problem is a `DatasetError` naming the file, the log (scene) and the field.

Keyframes (docs/data.md, MapTracker's converter):
- with sensor files (`sensors/lidar/*.feather`): the LiDAR sweeps whose 7 ring cameras all have an
  image within 25 ms (av2's `SynchronizationDB` rule: closest image, earlier one on a tie), then
  every `interval`-th of those, starting with the first;
- without sensor files: the pose rows whose `timestamp_ns` is a whole microsecond are the LiDAR
  sweep times (no camera filter), then every `interval`-th;
- or an explicit list of LiDAR timestamps (MapTR's oldsplit val frames).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from av2.map.map_api import ArgoverseStaticMap
from av2.geometry.se3 import SE3
from av2.utils.io import read_city_SE3_ego, read_ego_SE3_sensor, read_feather
from av2.utils.synchronization_database import get_timestamps_from_sensor_folder
from numpy.typing import NDArray

from histrackmap.datasets.base import DatasetError


IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]

RING_CAMERAS = ("ring_front_center", "ring_front_right", "ring_front_left", "ring_rear_right",
                "ring_rear_left", "ring_side_right", "ring_side_left")  # MapTracker's order
SPLIT_FOLDERS = ("train", "val", "test")
POSE_FILE = "city_SE3_egovehicle.feather"
INTRINSICS_FILE = "calibration/intrinsics.feather"
EXTRINSICS_FILE = "calibration/egovehicle_SE3_sensor.feather"
POSE_COLUMNS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
INTRINSICS_COLUMNS = ("fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px")


@dataclass(frozen=True)
class Av2Camera:
    name: str
    width: int
    height: int
    intrinsics: FloatArray  # 3x3
    ego_SE3_cam: FloatArray  # 4x4 (cam2ego)


@dataclass(frozen=True)
class Av2Log:
    """Where one log lives. `folder` is its split folder (train / val / test) under `root/sensor`."""

    root: Path
    folder: str
    log_id: str

    @property
    def log_dir(self) -> Path:
        return self.root / "sensor" / self.folder / self.log_id

    def relative(self, *parts: str) -> str:
        return "/".join(("sensor", self.folder, self.log_id) + parts)

    def error(self, problem: str, path: Path | str | None = None, field_name: str | None = None) -> DatasetError:
        return DatasetError(problem, path=path if path is not None else self.log_dir, scene_id=self.log_id,
                            field_name=field_name)

    # ---- map -------------------------------------------------------------------------------
    def map_path(self) -> Path:
        found = sorted((self.log_dir / "map").glob("log_map_archive_*.json"))
        if not found:
            raise self.error("no vector map file", path=self.log_dir / "map", field_name="log_map_archive_*.json")
        return found[0]

    def city_name(self) -> str:
        """As av2's `AV2SensorDataLoader.get_city_name`: from the map file name."""
        name = self.map_path().name
        parts = name.split("____")
        if len(parts) < 2:
            raise self.error("map file name carries no city name", path=self.map_path(), field_name="file name")
        return parts[1].split("_")[0]

    def load_map(self) -> ArgoverseStaticMap:
        path = self.map_path()
        try:
            return ArgoverseStaticMap.from_json(path)
        except json.JSONDecodeError as error:
            raise self.error(f"malformed or truncated map JSON ({error.msg} at line {error.lineno} column {error.colno})",
                             path=path, field_name="JSON document") from error
        except KeyError as error:
            raise self.error(f"map JSON lacks key {error.args[0]!r}", path=path, field_name=str(error.args[0])) from error
        except (TypeError, ValueError, AttributeError, IndexError) as error:
            field = _first_bad_map_field(path)
            raise self.error(f"malformed map JSON ({type(error).__name__}: {error})", path=path,
                             field_name=field) from error

    # ---- poses -----------------------------------------------------------------------------
    @cached_property
    def _poses(self) -> dict[int, SE3]:
        path = self.log_dir / POSE_FILE
        if not path.is_file():
            raise self.error("pose file missing", path=path, field_name=POSE_FILE)
        try:
            table = read_feather(path)
        except Exception as error:  # pyarrow raises several types for a damaged file
            raise self.error(f"unreadable pose file ({error})", path=path, field_name=POSE_FILE) from error
        for column in ("timestamp_ns",) + POSE_COLUMNS:
            if column not in table.columns:
                raise self.error("pose column missing", path=path, field_name=column)
        # av2's reader fails on the whole table for one bad quaternion: name the row first
        values = table.loc[:, list(POSE_COLUMNS)].to_numpy(dtype=np.float64)
        bad = ~np.isfinite(values)
        if bad.any():
            row, column = np.argwhere(bad)[0]
            ts = int(table["timestamp_ns"].iloc[row])
            raise self.error(f"non-finite pose value at timestamp {ts}", path=path, field_name=POSE_COLUMNS[column])
        zero = np.flatnonzero(np.linalg.norm(values[:, :4], axis=1) == 0.0)
        if len(zero):
            ts = int(table["timestamp_ns"].iloc[zero[0]])
            raise self.error(f"zero quaternion at timestamp {ts}", path=path, field_name="qw")
        return read_city_SE3_ego(self.log_dir)

    def pose_timestamps(self) -> IntArray:
        return np.fromiter(self._poses.keys(), dtype=np.int64, count=len(self._poses))

    def city_SE3_ego(self, timestamps_ns: IntArray) -> FloatArray:
        """(K, 4, 4) ego poses at exactly these timestamps (av2's `read_city_SE3_ego`), checked finite."""
        path = self.log_dir / POSE_FILE
        poses = self._poses
        out = np.zeros((len(timestamps_ns), 4, 4))
        for k, ts in enumerate(np.asarray(timestamps_ns).tolist()):
            pose = poses.get(ts)
            if pose is None:
                raise self.error(f"no pose at timestamp {ts}", path=path, field_name="timestamp_ns")
            out[k] = pose.transform_matrix
        return out

    # ---- calibration -----------------------------------------------------------------------
    def ring_cameras(self) -> tuple[Av2Camera, ...]:
        intrinsics_path = self.log_dir / INTRINSICS_FILE
        extrinsics_path = self.log_dir / EXTRINSICS_FILE
        for path in (intrinsics_path, extrinsics_path):
            if not path.is_file():
                raise self.error("calibration file missing", path=path, field_name=path.name)
        try:
            intrinsics = read_feather(intrinsics_path).set_index("sensor_name")
            ego_SE3_sensor = read_ego_SE3_sensor(self.log_dir)
        except KeyError as error:
            raise self.error(f"calibration column missing ({error})", path=intrinsics_path,
                             field_name=str(error.args[0])) from error
        except Exception as error:
            raise self.error(f"unreadable calibration ({error})", path=intrinsics_path,
                             field_name="calibration") from error
        cameras = []
        for name in RING_CAMERAS:
            if name not in intrinsics.index:
                raise self.error(f"no intrinsics for {name}", path=intrinsics_path, field_name="sensor_name")
            if name not in ego_SE3_sensor:
                raise self.error(f"no extrinsics for {name}", path=extrinsics_path, field_name="sensor_name")
            row = intrinsics.loc[name]
            for column in INTRINSICS_COLUMNS:
                value = float(row[column]) if column in row.index else float("nan")
                if not np.isfinite(value):
                    raise self.error(f"intrinsics of {name}: {column} = {value} is not a finite number",
                                     path=intrinsics_path, field_name=column)
            ego_SE3_cam = np.asarray(ego_SE3_sensor[name].transform_matrix, dtype=np.float64)
            if not np.all(np.isfinite(ego_SE3_cam)):
                raise self.error(f"extrinsics of {name} are not finite", path=extrinsics_path,
                                 field_name="qw, qx, qy, qz, tx_m, ty_m, tz_m")
            k = np.array([[row["fx_px"], 0.0, row["cx_px"]], [0.0, row["fy_px"], row["cy_px"]], [0.0, 0.0, 1.0]],
                         dtype=np.float64)
            cameras.append(Av2Camera(name=name, width=int(row["width_px"]), height=int(row["height_px"]),
                                     intrinsics=k, ego_SE3_cam=ego_SE3_cam))
        return tuple(cameras)

    # ---- sensor files ----------------------------------------------------------------------
    def lidar_timestamps(self) -> IntArray | None:
        """Sweep times from `sensors/lidar/*.feather`, or None when the log has no sensor files."""
        folder = self.log_dir / "sensors" / "lidar"
        if not folder.is_dir():
            return None
        ts = _sensor_timestamps(self, folder, "*.feather")
        return ts if len(ts) else None

    def camera_timestamps(self) -> dict[str, IntArray]:
        folder = self.log_dir / "sensors" / "cameras"
        return {name: _sensor_timestamps(self, folder / name, "*.jpg") for name in RING_CAMERAS}

    def sensor_folders(self) -> list[str]:
        """Relative paths of the sensor folders present (their entry names fingerprint the sweeps)."""
        out = []
        for parts in [("sensors", "lidar")] + [("sensors", "cameras", name) for name in RING_CAMERAS]:
            if (self.log_dir.joinpath(*parts)).is_dir():
                out.append(self.relative(*parts))
        return out


@dataclass(frozen=True)
class Keyframes:
    """Keyframe LiDAR times and, per keyframe, the 7 ring cameras' image times (RING_CAMERAS order)."""

    timestamps_ns: IntArray  # (K,)
    camera_timestamps_ns: IntArray  # (K, 7)
    from_sensor_files: bool


def select_keyframes(log: Av2Log, *, interval: int, camera_sync_ns: int,
                     frame_list_ns: tuple[int, ...] | None = None) -> Keyframes:
    """The log's keyframes by the rules of this module's docstring."""
    lidar = log.lidar_timestamps()
    if frame_list_ns is not None:
        ts = np.asarray(sorted(frame_list_ns), dtype=np.int64)
        cams = _cameras_or_sweep_times(log, ts, lidar is not None)
        return Keyframes(ts, cams, lidar is not None)
    if lidar is not None:
        ts, cams = synchronised_sweeps(lidar, log.camera_timestamps(), camera_sync_ns)
        source = "LiDAR sweeps with all 7 ring camera images within " f"{camera_sync_ns / 1e6:g} ms"
        from_sensors = True
    else:
        pose_ts = log.pose_timestamps()
        ts = lidar_times_from_poses(pose_ts)
        cams = np.repeat(ts[:, None], len(RING_CAMERAS), axis=1)
        source = "pose rows at whole-microsecond timestamps (LiDAR sweep times)"
        from_sensors = False
    if len(ts) == 0:
        raise log.error(f"no keyframes: the log has no {source}", field_name="timestamp_ns")
    return Keyframes(ts[::interval], cams[::interval], from_sensors)


def lidar_times_from_poses(pose_timestamps_ns: IntArray) -> IntArray:
    """Sorted distinct pose timestamps that are whole microseconds (the LiDAR sweep times)."""
    ts = np.asarray(pose_timestamps_ns, dtype=np.int64)
    return np.unique(ts[ts % 1000 == 0])


def synchronised_sweeps(lidar_ns: IntArray, cameras_ns: dict[str, IntArray],
                        sync_ns: int) -> tuple[IntArray, IntArray]:
    """Sweeps whose every ring camera has an image within `sync_ns` (closest image, earlier on a tie).

    Returns the kept sweep times (K,) and their image times (K, 7) in RING_CAMERAS order.
    """
    lidar_ns = np.sort(np.asarray(lidar_ns, dtype=np.int64))
    closest = np.zeros((len(lidar_ns), len(RING_CAMERAS)), dtype=np.int64)
    ok = np.ones(len(lidar_ns), dtype=bool)
    for c, name in enumerate(RING_CAMERAS):
        images = np.sort(np.asarray(cameras_ns.get(name, ()), dtype=np.int64))
        if len(images) == 0:
            ok[:] = False
            continue
        right = np.clip(np.searchsorted(images, lidar_ns, side="left"), 0, len(images) - 1)
        left = np.clip(right - 1, 0, len(images) - 1)
        d_left = np.abs(images[left] - lidar_ns)
        d_right = np.abs(images[right] - lidar_ns)
        pick = np.where(d_left <= d_right, left, right)
        closest[:, c] = images[pick]
        ok &= np.abs(closest[:, c] - lidar_ns) <= sync_ns
    return lidar_ns[ok], closest[ok]


def _cameras_or_sweep_times(log: Av2Log, ts: IntArray, has_sensor_files: bool) -> IntArray:
    if not has_sensor_files:
        return np.repeat(ts[:, None], len(RING_CAMERAS), axis=1)
    cams = log.camera_timestamps()
    out = np.repeat(ts[:, None], len(RING_CAMERAS), axis=1)
    for c, name in enumerate(RING_CAMERAS):
        images = np.sort(cams[name])
        if len(images):
            idx = np.abs(images[None, :] - ts[:, None]).argmin(axis=1)
            out[:, c] = images[idx]
    return out


def _sensor_timestamps(log: Av2Log, folder: Path, pattern: str) -> IntArray:
    if not folder.is_dir():
        return np.zeros(0, dtype=np.int64)
    try:
        return np.asarray(get_timestamps_from_sensor_folder(str(folder / pattern)), dtype=np.int64)
    except ValueError as error:
        raise log.error(f"sensor file name is not a timestamp ({error})", path=folder, field_name="file name") from error


def _first_bad_map_field(path: Path) -> str:
    """Best effort: the top-level map section whose records av2 could not read."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return "JSON document"
    for section in ("drivable_areas", "lane_segments", "pedestrian_crossings"):
        if not isinstance(data.get(section), dict):
            return section
    return "lane_segments"
