"""Ego drives: along lane successors, at realistic speeds, with clear errors when too short."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon, box

from histrackmap.synthetic.config import DriveConfig, WorldConfig
from histrackmap.synthetic.route import drive_route, plan_drive, plan_route
from histrackmap.synthetic.world import generate_world


@pytest.fixture(scope="module")
def world():
    return generate_world(WorldConfig(seed=0))


def test_routes_follow_successors_and_drives_respect_speed_limits(world):
    config = DriveConfig()
    for seed in range(6):
        drive = plan_drive(world, config, np.random.default_rng(seed))
        ids = drive.route.lane_ids
        assert all(b in world.lane_by_id[a].successors for a, b in zip(ids[:-1], ids[1:]))
        t = np.arange(0.0, config.duration_s, 0.01)
        s = drive.s_at(t)
        v = np.diff(s) / 0.01
        assert v.min() >= -1e-9 and v.max() <= config.max_speed_mps + 1e-6
        # braking and acceleration limits hold on the knots (0.5 m apart)
        segment_dt = np.diff(drive.t_knots_s)
        dv = np.diff(np.diff(drive.s_knots_m) / segment_dt)
        accel = dv / ((segment_dt[:-1] + segment_dt[1:]) / 2.0)
        assert accel.max() <= config.accel_mps2 * 1.05 and accel.min() >= -config.decel_mps2 * 1.05
        # the ego is on a lane centre line, heading along it
        poses = drive.poses_at(t[::50])
        centres = shapely.MultiLineString([world.lane_by_id[i].centerline for i in ids])
        assert shapely.distance(shapely.points(poses[:, :2, 3]), centres).max() < 1e-6
        assert np.allclose(np.linalg.det(poses[:, :3, :3]), 1.0)


def test_same_seed_same_drive(world):
    a = plan_drive(world, DriveConfig(), np.random.default_rng(4))
    b = plan_drive(world, DriveConfig(), np.random.default_rng(4))
    c = plan_drive(world, DriveConfig(), np.random.default_rng(5))
    assert a.route.lane_ids == b.route.lane_ids and np.array_equal(a.t_knots_s, b.t_knots_s)
    assert a.route.lane_ids != c.route.lane_ids


def test_map_elements_enter_leave_and_reappear(world):
    """Crosswalks (ids) seen in the 60x30 ROI over 2 Hz frames of 20 s drives: some come and go, and
    some come back after leaving (the ego turns or drives around a block)."""
    entered = left = reappeared = 0
    for seed in range(8):
        drive = plan_drive(world, DriveConfig(), np.random.default_rng(seed))
        poses = drive.poses_at(np.arange(0.0, 20.0, 0.5))
        seen = []
        for pose in poses:
            roi = shapely.affinity.affine_transform(box(-30, -15, 30, 15), [pose[0, 0], pose[0, 1], pose[1, 0], pose[1, 1], pose[0, 3], pose[1, 3]])
            seen.append({c.id for c in world.crosswalks if roi.intersects(Polygon(c.polygon))})
        for crosswalk in world.crosswalks:
            visible = np.array([crosswalk.id in frame for frame in seen])
            changes = np.flatnonzero(np.diff(visible.astype(int)))
            entered += int(np.any(np.diff(visible.astype(int)) == 1))
            left += int(np.any(np.diff(visible.astype(int)) == -1))
            reappeared += int(len(changes) >= 3 or (len(changes) >= 2 and not visible[0]))
    assert entered > 5 and left > 5 and reappeared >= 1


def test_scene_longer_than_the_route_is_an_error(world):
    route = plan_route(world, 60.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="needs more road"):
        drive_route(route, DriveConfig(duration_s=20.0, p_stop_at_junction=0.0, p_start_stopped=0.0), np.random.default_rng(0))


@pytest.mark.parametrize("kwargs, message", [
    (dict(duration_s=0.0), "duration_s"),
    (dict(max_speed_mps=20.0), "15 m/s"),
    (dict(cruise_speed_mps=(10.0, 5.0)), "cruise"),
    (dict(p_turn=2.0), "probability"),
])
def test_bad_drive_configs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DriveConfig(**kwargs)


def test_unknown_start_lane(world):
    with pytest.raises(ValueError, match="unknown start lane"):
        plan_route(world, 100.0, np.random.default_rng(0), start_lane_id=-1)
