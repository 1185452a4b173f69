"""simulate -> (tracker) -> merge -> metrics: as the noise level grows, mAP and G-mAP fall (fixed seeds)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import shapely
import shapely.geometry

from data_specs import gt_instances as gt_spec
from data_specs.common import points_to_arrow
from histrackmap.geometry.se3 import inverse_se3, se2_matrix, transform_points_2d
from histrackmap.predictors.simulate import noise_level, simulate_scene
from histrackmap.predictors.tables import frames_table
from histrackmap.tracking import TrackerConfig, track_scene
from histrackmap.types import MapClass

metrics = pytest.importorskip("histrackmap.metrics")
merge = pytest.importorskip("histrackmap.merge")

SCENE = "levels-scene"


def road_scene(n_frames: int = 24) -> tuple[pa.Table, pa.Table]:
    """A gently curving 4-lane road with two crosswalks; the ego drives 2.5 m per frame along it."""
    s = np.linspace(-40.0, 120.0, 161)
    centre = np.column_stack([s, 0.002 * s ** 2])
    tangent = np.gradient(centre, axis=0)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]]) / np.linalg.norm(tangent, axis=1)[:, None]
    world = [(int(MapClass.BOUNDARY), centre + 7.5 * normal), (int(MapClass.BOUNDARY), centre - 7.5 * normal)]
    world += [(int(MapClass.DIVIDER), centre + offset * normal) for offset in (-3.6, 0.0, 3.6)]
    for i in (80, 140):  # crosswalks 4 m wide across the road at s = 40 m and s = 100 m
        c, t, n = centre[i], tangent[i] / np.linalg.norm(tangent[i]), normal[i]
        ring = np.array([c + 2 * t - 7.5 * n, c + 2 * t + 7.5 * n, c - 2 * t + 7.5 * n, c - 2 * t - 7.5 * n])
        world.append((int(MapClass.PED_CROSSING), ring))
    poses = []
    for k in range(n_frames):
        i = 40 + int(2.5 * k)
        heading = np.arctan2(tangent[i, 1], tangent[i, 0])
        poses.append(se2_matrix(float(heading), float(centre[i, 0]), float(centre[i, 1])))
    poses = np.stack(poses)
    rows = {"frame": [], "cls": [], "pts": [], "track": []}
    roi = shapely.box(-30, -15, 30, 15)
    for k, local2global in enumerate(poses):
        global2local = inverse_se3(local2global)
        for track, (class_id, geometry) in enumerate(world):
            local = transform_points_2d(global2local, geometry)
            if class_id == int(MapClass.PED_CROSSING):
                clipped = shapely.Polygon(local).intersection(roi)
                if clipped.is_empty or clipped.area < 1.0:
                    continue
                line = np.asarray(shapely.geometry.polygon.orient(clipped, 1.0).exterior.coords)  # counter-clockwise
            else:
                clipped = shapely.LineString(local).intersection(roi)
                if clipped.is_empty or clipped.length < 1.0:
                    continue
                line = np.asarray(clipped.coords)
            rows["frame"].append(k)
            rows["cls"].append(class_id)
            rows["pts"].append(line)
            rows["track"].append(track)
    n = len(rows["frame"])
    gt = pa.table({
        "dataset": pa.array(["av2"] * n), "scene_id": pa.array([SCENE] * n),
        "frame_index": pa.array(np.array(rows["frame"], dtype=np.int32)),
        "class_id": pa.array(np.array(rows["cls"], dtype=np.int8)),
        "points": points_to_arrow(rows["pts"]), "gt_track_id": pa.array(rows["track"], type=pa.int64()),
    })
    return frames_table("av2", SCENE, poses, location="synthetic"), gt_spec.validate(gt.cast(gt_spec.SCHEMA))


@pytest.mark.parametrize("ids_from", ["simulator", "tracker"])
def test_map_and_gmap_decrease_as_the_simulated_noise_grows(ids_from):
    frames, gt = road_scene()
    config = metrics.MetricsConfig(metrics=("map", "gmap"))
    maps, gmaps = [], []
    for level in range(4):
        predictions = simulate_scene(frames, gt, noise_level(level, seed=11, emit_track_ids=ids_from == "simulator"))
        if ids_from == "tracker":
            predictions = track_scene(frames, predictions, TrackerConfig(keep_untracked=False))
        global_map = merge.merge_scene(frames, predictions, merge.MergeConfig())
        scene_metrics = metrics.evaluate_scene(frames, gt, predictions, global_map, config)
        maps.append(scene_metrics.records["map"].mean_ap())
        gmaps.append(scene_metrics.records["gmap"].mean_ap())
    # Level 0 is the GT itself. G-AP at 0.25 m is lost on the curved lines even so: the merge's
    # final simplify(0.5 m) (MapTracker's) moves a gentle curve by up to 0.5 m (G-mAP 0.83, 1.0 on
    # a straight road).
    assert maps[0] > 0.95 and gmaps[0] > 0.8, (maps, gmaps)
    assert all(a > b for a, b in zip(maps, maps[1:])), maps
    assert all(a > b for a, b in zip(gmaps, gmaps[1:])), gmaps
