"""Sensor rigs of the synthetic logs: an AV2-like rig (7 ring cameras, 2 stereo, 2 LiDARs) and
the nuScenes rig (from the nuScenes writer), as `PinholeCamera`s for the renderer.

The AV2 mounting poses are those of a real AV2 vehicle calibration; the intrinsics are those of the
same vehicle scaled to the demo resolution, with zero distortion (the renderer is an ideal pinhole).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from histrackmap.geometry import exact
from histrackmap.synthetic.elements import FloatArray
from histrackmap.synthetic.render import PinholeCamera

RING_CAMERAS = ("ring_front_center", "ring_front_left", "ring_front_right", "ring_rear_left", "ring_rear_right",
                "ring_side_left", "ring_side_right")
STEREO_CAMERAS = ("stereo_front_left", "stereo_front_right")

# sensor: (qw, qx, qy, qz, tx_m, ty_m, tz_m), sensor -> ego
_AV2_EXTRINSICS = {
    "ring_front_center": (0.501645, -0.498620, 0.501070, -0.498657, 1.635018, 0.002676, 1.397967),
    "ring_front_left": (0.637044, -0.668888, 0.276862, -0.264784, 1.545780, 0.203698, 1.394255),
    "ring_front_right": (0.264029, -0.277286, 0.670261, -0.635729, 1.551260, -0.199230, 1.397918),
    "ring_rear_left": (0.601889, -0.603460, -0.369956, 0.369727, 1.090193, 0.126106, 1.418716),
    "ring_rear_right": (-0.368356, 0.368223, 0.603709, -0.603541, 1.100521, -0.127168, 1.415009),
    "ring_side_left": (0.687734, -0.721480, -0.059285, 0.054543, 1.305545, 0.275683, 1.407449),
    "ring_side_right": (-0.056086, 0.053602, 0.723359, -0.686100, 1.305500, -0.278796, 1.395995),
    "stereo_front_left": (0.500842, -0.499026, 0.500668, -0.499461, 1.625064, 0.250715, 1.190953),
    "stereo_front_right": (0.503349, -0.499190, 0.498505, -0.498941, 1.630594, -0.247706, 1.190142),
    "up_lidar": (0.999987, 0.0, 0.0, -0.005085, 1.350180, 0.0, 1.640420),
    "down_lidar": (-0.000538, -0.994920, 0.100671, -0.000141, 1.346761, 0.004567, 1.525496),
}
# camera: (fx_px, cx_px, cy_px, width_px, height_px) at full resolution
_AV2_INTRINSICS = {
    "ring_front_center": (1776.041484, 777.990573, 1013.524325, 1550, 2048),
    "ring_front_left": (1687.527783, 1031.443711, 768.253849, 2048, 1550),
    "ring_front_right": (1685.884090, 1028.006768, 766.158223, 2048, 1550),
    "ring_rear_left": (1683.942719, 1029.043729, 765.769259, 2048, 1550),
    "ring_rear_right": (1689.244769, 1027.011771, 770.819067, 2048, 1550),
    "ring_side_left": (1688.195049, 1027.715709, 765.545220, 2048, 1550),
    "ring_side_right": (1686.763847, 1028.958596, 764.848277, 2048, 1550),
    "stereo_front_left": (1689.592559, 1024.542828, 763.972562, 2048, 1550),
    "stereo_front_right": (1690.515378, 1023.948054, 767.021130, 2048, 1550),
}


def quat_wxyz_to_matrix(q: FloatArray) -> FloatArray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / exact.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def se3_from_quat(q_wxyz: FloatArray, t_xyz: FloatArray) -> FloatArray:
    transform = np.eye(4)
    transform[:3, :3] = quat_wxyz_to_matrix(q_wxyz)
    transform[:3, 3] = t_xyz
    return transform


def matrix_to_quat_wxyz(rotation: FloatArray) -> FloatArray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.zeros(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= exact.norm(q)
    return q if q[0] >= 0 else -q


@dataclass(frozen=True)
class Av2Rig:
    """AV2 sensors at `scale` of the real image size (0.2: ring 410x310, front centre 310x410)."""

    scale: float = 0.2

    def __post_init__(self) -> None:
        if not 0.02 <= self.scale <= 1.0:
            raise ValueError(f"Av2Rig.scale must be in [0.02, 1], got {self.scale}")

    def ego_SE3_sensor(self, name: str) -> FloatArray:
        values = _AV2_EXTRINSICS[name]
        return se3_from_quat(values[:4], values[4:])

    @property
    def sensor_names(self) -> tuple[str, ...]:
        return tuple(_AV2_EXTRINSICS)

    def camera(self, name: str) -> PinholeCamera:
        fx, cx, cy, width, height = _AV2_INTRINSICS[name]
        w, h = int(round(width * self.scale)), int(round(height * self.scale))
        sx, sy = w / width, h / height
        K = np.array([[fx * sx, 0.0, cx * sx], [0.0, fx * sy, cy * sy], [0.0, 0.0, 1.0]])
        return PinholeCamera.from_matrices(name, w, h, K, self.ego_SE3_sensor(name))

    def cameras(self, names: tuple[str, ...] = RING_CAMERAS + STEREO_CAMERAS) -> list[PinholeCamera]:
        return [self.camera(name) for name in names]


def nuscenes_cameras(rig) -> list[PinholeCamera]:  # noqa: ANN001 - nuscenes_rig.CameraRig
    """Renderer cameras of a nuScenes writer rig."""
    return [PinholeCamera.from_matrices(c.channel, c.width, c.height, c.K, c.ego_SE3_camera) for c in rig.cameras]
