"""Fixtures of the dataset tests: a generated nuScenes dataroot (a straight road at 30 degrees, one crossing,
one 4-keyframe scene) read with the real devkit."""

from __future__ import annotations

import math

import pytest


@pytest.fixture(scope="module")
def nusc_root(tmp_path_factory):
    from histrackmap.synthetic.nuscenes_rig import CameraRig
    from histrackmap.synthetic.nuscenes_straight_road import StraightRoad, straight_road_dataset
    from histrackmap.synthetic.nuscenes_writer import write_nuscenes_dataroot

    road = StraightRoad(origin_xy=(50.0, 40.0), heading_rad=math.radians(30.0), length_m=200.0, crossing_s_m=(120.0,))
    scenes = (road.scene("scene-0103", start_s_m=60.0, lane_t_m=1.75, speed_mps=10.0, n_keyframes=4,
                         start_timestamp_us=1_533_000_000_000_000),)
    spec = straight_road_dataset(road, scenes, rig=CameraRig.nuscenes_default(48, 27))
    return write_nuscenes_dataroot(tmp_path_factory.mktemp("nusc") / "root", spec)
