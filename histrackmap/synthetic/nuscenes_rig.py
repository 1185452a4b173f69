"""Sensor rig records for the nuScenes writer: poses, cameras, LiDAR, and a realistic default rig.

Conventions are nuScenes': rotations are unit quaternions `(w, x, y, z)`; a sensor's
`translation_m` / `rotation_wxyz` map sensor-frame points into the ego frame (x forward, y left,
z up); a camera frame has z along the optical axis, x right, y down; LIDAR_TOP has x to the
vehicle's right and y forward (it is mounted rotated about -90 deg in yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pyquaternion import Quaternion

from histrackmap.geometry import exact

CAMERA_CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
LIDAR_CHANNEL = "LIDAR_TOP"

# camera frame (z forward, x right, y down) -> ego frame (x forward, y left, z up) for a camera looking along ego x
_EGO_R_CAMERA_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _vector(value: object, size: int, what: str) -> tuple[float, ...]:
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.shape != (size,):
        raise ValueError(f"{what}: expected {size} numbers, got shape {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{what}: non-finite value {array.tolist()}")
    return tuple(float(v) for v in array)


def _unit_quaternion(value: object, what: str) -> tuple[float, float, float, float]:
    q = _vector(value, 4, what)
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > 1e-6:
        raise ValueError(f"{what}: quaternion (w, x, y, z) must have unit norm, got norm {norm:.9f}")
    return q  # type: ignore[return-value]


def quaternion_from_matrix(rotation: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a 3x3 rotation, w >= 0."""
    q = Quaternion(matrix=np.asarray(rotation, dtype=np.float64), atol=1e-7)  # its checks, then its trace method
    w, x, y, z = exact.unit_quaternion(q.elements).tolist()
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)


def yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0))


def _matrix(translation: tuple[float, ...], rotation_wxyz: tuple[float, ...]) -> NDArray[np.float64]:
    transform = np.eye(4)
    transform[:3, :3] = exact.quaternion_matrix(rotation_wxyz)
    transform[:3, 3] = translation
    return transform


@dataclass(frozen=True)
class EgoPose:
    """Ego pose at `timestamp_us` (microseconds, nuScenes' clock): ego frame -> global map frame."""

    timestamp_us: int
    translation_m: tuple[float, float, float]
    rotation_wxyz: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        if isinstance(self.timestamp_us, bool) or int(self.timestamp_us) != self.timestamp_us or self.timestamp_us < 0:
            raise ValueError(f"ego pose timestamp_us must be a non-negative integer, got {self.timestamp_us!r}")
        object.__setattr__(self, "timestamp_us", int(self.timestamp_us))
        object.__setattr__(self, "translation_m", _vector(self.translation_m, 3, f"ego pose at {self.timestamp_us} us translation"))
        object.__setattr__(self, "rotation_wxyz", _unit_quaternion(self.rotation_wxyz, f"ego pose at {self.timestamp_us} us rotation"))

    @classmethod
    def planar(cls, timestamp_us: int, x_m: float, y_m: float, yaw_rad: float, z_m: float = 0.0) -> "EgoPose":
        return cls(timestamp_us, (x_m, y_m, z_m), yaw_quaternion(yaw_rad))

    @property
    def global_SE3_ego(self) -> NDArray[np.float64]:
        return _matrix(self.translation_m, self.rotation_wxyz)


@dataclass(frozen=True)
class CameraSpec:
    """One camera: image size (px), 3x3 intrinsics (row-major, px) and its camera -> ego pose."""

    channel: str
    width: int
    height: int
    intrinsics: tuple[float, ...]  # 9 values, row-major K
    translation_m: tuple[float, float, float]
    rotation_wxyz: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        if self.channel not in CAMERA_CHANNELS:
            raise ValueError(f"unknown camera channel {self.channel!r} (known: {', '.join(CAMERA_CHANNELS)})")
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"{self.channel}: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "intrinsics", _vector(self.intrinsics, 9, f"{self.channel} intrinsics"))
        object.__setattr__(self, "translation_m", _vector(self.translation_m, 3, f"{self.channel} translation"))
        object.__setattr__(self, "rotation_wxyz", _unit_quaternion(self.rotation_wxyz, f"{self.channel} rotation"))

    @property
    def K(self) -> NDArray[np.float64]:  # noqa: N802 - the usual name
        return np.array(self.intrinsics).reshape(3, 3)

    @property
    def ego_SE3_camera(self) -> NDArray[np.float64]:
        return _matrix(self.translation_m, self.rotation_wxyz)


@dataclass(frozen=True)
class LidarSpec:
    """LIDAR_TOP's lidar -> ego pose."""

    translation_m: tuple[float, float, float]
    rotation_wxyz: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "translation_m", _vector(self.translation_m, 3, "LIDAR_TOP translation"))
        object.__setattr__(self, "rotation_wxyz", _unit_quaternion(self.rotation_wxyz, "LIDAR_TOP rotation"))

    @property
    def ego_SE3_lidar(self) -> NDArray[np.float64]:
        return _matrix(self.translation_m, self.rotation_wxyz)


# Mounting of the six cameras on the nuScenes Renault Zoe: (channel, yaw deg, translation m, focal px at 1600x900)
_NUSCENES_CAMERAS = (
    ("CAM_FRONT", 0.0, (1.70, 0.016, 1.51), 1266.4),
    ("CAM_FRONT_RIGHT", -55.0, (1.55, -0.493, 1.50), 1260.8),
    ("CAM_FRONT_LEFT", 55.0, (1.52, 0.495, 1.51), 1272.6),
    ("CAM_BACK", 180.0, (0.028, 0.003, 1.58), 809.2),
    ("CAM_BACK_LEFT", 110.0, (1.04, 0.485, 1.59), 1256.7),
    ("CAM_BACK_RIGHT", -110.0, (1.01, -0.481, 1.56), 1259.5),
)
# A real LIDAR_TOP calibration of the fleet: 0.94 m ahead, 1.84 m up, about -90 deg yaw, slight tilt.
NUSCENES_LIDAR_TOP = LidarSpec((0.943713, 0.0, 1.84023),
                               (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817))


@dataclass(frozen=True)
class CameraRig:
    """The six nuScenes cameras (each channel once) and LIDAR_TOP, plus the vehicle name for logs."""

    cameras: tuple[CameraSpec, ...]
    lidar: LidarSpec = NUSCENES_LIDAR_TOP
    vehicle: str = "n015"

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        channels = sorted(c.channel for c in self.cameras)
        if channels != sorted(CAMERA_CHANNELS):
            raise ValueError(f"the rig needs each of {', '.join(CAMERA_CHANNELS)} exactly once, got {channels}")

    def camera(self, channel: str) -> CameraSpec:
        for camera in self.cameras:
            if camera.channel == channel:
                return camera
        raise KeyError(channel)

    @classmethod
    def nuscenes_default(cls, width: int = 1600, height: int = 900, lidar: LidarSpec = NUSCENES_LIDAR_TOP,
                         vehicle: str = "n015") -> "CameraRig":
        """The nuScenes camera layout (mount yaw, position, focal length) scaled to `width` x `height`."""
        scale_x, scale_y = width / 1600.0, height / 900.0
        cameras = []
        for channel, yaw_deg, translation, focal_px in _NUSCENES_CAMERAS:
            yaw = math.radians(yaw_deg)
            ego_R_yaw = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
            intrinsics = (focal_px * scale_x, 0.0, width / 2.0, 0.0, focal_px * scale_y, height / 2.0, 0.0, 0.0, 1.0)
            cameras.append(CameraSpec(channel, width, height, intrinsics, translation,
                                      quaternion_from_matrix(exact.matmul(ego_R_yaw, _EGO_R_CAMERA_FORWARD))))
        return cls(tuple(cameras), lidar, vehicle)
