"""The area a scene drove: the union of its frames' ROI boxes in the location's frame.

A frame sees the ROI box centred on the ego origin, x forward (docs/data.md), rotated by the ego's yaw: what
GlobalMapNet's `generate_patch_box` makes of the ego pose (`ego2global`, as its
`GlobalMapNetHead.get_global_map_infos` records it), the yaw being the quaternion's
(atan2(R10, R00)), so pitch and roll do not shrink the box. Not `local2global`: in nuScenes that
is the LiDAR, ~0.94 m ahead of the ego origin. A place's drive count is the number of scenes
whose driven area contains it.
"""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.types import Roi

FloatArray = NDArray[np.float64]


def patch_boxes(global_SE3_ego: FloatArray, roi: Roi) -> NDArray[np.object_]:
    """(F,) shapely Polygons: each frame's ROI box in the global frame (counter-clockwise)."""
    poses = np.asarray(global_SE3_ego, dtype=np.float64).reshape(-1, 4, 4)
    hx, hy = roi.half_x_m, roi.half_y_m
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    cos, sin = np.cos(yaw), np.sin(yaw)
    rotation = np.stack([np.stack([cos, -sin], axis=-1), np.stack([sin, cos], axis=-1)], axis=1)
    translation = poses[:, :2, 3]
    rings = np.einsum("fij,cj->fci", rotation, corners) + translation[:, None, :]
    return shapely.polygons(rings)


def driven_area(global_SE3_ego: FloatArray, roi: Roi) -> shapely.Geometry:
    """Union of the frames' ROI boxes (an empty Polygon for no frames); `frames.ego2global`."""
    boxes = patch_boxes(global_SE3_ego, roi)
    if len(boxes) == 0:
        return shapely.Polygon()
    return shapely.union_all(boxes)


def drive_counts(areas: list[shapely.Geometry], points_xy: FloatArray) -> NDArray[np.int64]:
    """For each point, how many of the scenes' driven areas contain it (boundary included)."""
    points_xy = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    counts = np.zeros(len(points_xy), dtype=np.int64)
    for area in areas:
        if area.is_empty:
            continue
        shapely.prepare(area)
        counts += shapely.intersects_xy(area, points_xy[:, 0], points_xy[:, 1])
    return counts


DRIVE_BUCKETS: tuple[tuple[str, int, int], ...] = (("1", 1, 1), ("2-3", 2, 3), ("4+", 4, 1 << 30))
"""Breakdown of the metrics by how many scenes drove an area: (name, lowest count, highest count)."""


def bucket_of(count: NDArray[np.int64]) -> NDArray[np.object_]:
    """The drive bucket name of each count ("" for 0: never driven)."""
    out = np.full(len(count), "", dtype=object)
    for name, low, high in DRIVE_BUCKETS:
        out[(count >= low) & (count <= high)] = name
    return out
