"""The camera renderer: geometry (paint where the map has it, sky above the horizon), determinism,
per-scene variation, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString

from histrackmap.synthetic.config import DriveConfig
from histrackmap.synthetic.nuscenes_rig import CameraRig
from histrackmap.synthetic.paint import crosswalk_stripes, mark_strokes, paint_map_from_world
from histrackmap.synthetic.elements import MarkType
from histrackmap.synthetic.render import PinholeCamera, RenderConfig, RenderStyle, SceneRenderer, encode_jpeg
from histrackmap.synthetic.rig import Av2Rig, nuscenes_cameras
from histrackmap.synthetic.route import plan_drive


@pytest.fixture(scope="module")
def scene(tiny_world):
    paint = paint_map_from_world(tiny_world)
    cameras = nuscenes_cameras(CameraRig.nuscenes_default(480, 270))
    drive = plan_drive(tiny_world, DriveConfig(duration_s=6.0), np.random.default_rng(3))
    return paint, cameras, drive


def _world_divider_points(world, step: float = 0.25) -> np.ndarray:  # noqa: ANN001
    points = []
    for divider in world.dividers:
        line = LineString(divider.points)
        points += [line.interpolate(t).coords[0] for t in np.arange(0.0, line.length, step)]
    return np.array(points)


def test_paint_lands_where_the_map_has_it(tiny_world, scene, checks):
    paint, cameras, drive = scene
    renderer = SceneRenderer(paint, cameras, RenderStyle.from_seed(5))
    painted = checks.painted(tiny_world, _world_divider_points(tiny_world))
    centres = checks.lane_centres(tiny_world)
    totals = dict(divider_points=0, divider_hits=0, centre_points=0, centre_asphalt=0, sky_pixels=0, sky_ok=0)
    for pose in drive.poses_at(np.arange(0.0, 6.0, 1.0)):
        for camera in cameras:
            image = renderer.render(camera.name, pose)
            assert image.shape == (270, 480, 3) and image.dtype == np.uint8
            result = checks.projection(image, camera.K, pose @ camera.ego_SE3_cam_matrix, painted, centres)
            for key in totals:
                totals[key] += result[key]
    assert totals["divider_hits"] >= 0.95 * totals["divider_points"] > 300
    assert totals["centre_asphalt"] >= 0.95 * totals["centre_points"] > 300
    assert totals["sky_ok"] >= 0.99 * totals["sky_pixels"] > 0


SMALL = RenderConfig(fine_tiles=8, fine_radius_m=20.0, coarse_tiles=6, max_ground_m=100.0)


def test_same_inputs_same_pixels_and_scenes_differ(scene):
    paint, cameras, drive = scene
    front = [c for c in cameras if c.name == "CAM_FRONT"]
    pose = drive.poses_at(np.array([2.0]))[0]
    renderer = SceneRenderer(paint, front, RenderStyle.from_seed(1), SMALL)
    a = renderer.render("CAM_FRONT", pose, noise_seed=7)
    b = SceneRenderer(paint, front, RenderStyle.from_seed(1), SMALL).render("CAM_FRONT", pose, noise_seed=7)
    assert np.array_equal(a, b)
    assert encode_jpeg(a) == encode_jpeg(b)
    noisy = renderer.render("CAM_FRONT", pose, noise_seed=8)
    difference = np.abs(noisy.astype(int) - a.astype(int))
    assert 0 < difference.mean() < 8  # mild sensor noise and exposure jitter
    other = SceneRenderer(paint, front, RenderStyle.from_seed(2), SMALL).render("CAM_FRONT", pose, noise_seed=7)
    assert np.abs(other.astype(int) - a.astype(int)).mean() > 3  # another scene's look
    assert RenderStyle.from_seed(3) == RenderStyle.from_seed(3) != RenderStyle.from_seed(4)


def test_texture_windows_are_rebuilt_seamlessly_as_the_ego_moves(scene):
    """An image does not depend on where the texture windows happened to be built."""
    paint, cameras, drive = scene
    front = [c for c in cameras if c.name == "CAM_FRONT"]
    poses = drive.poses_at(np.arange(0.0, 6.0, 0.5))
    moving = SceneRenderer(paint, front, RenderStyle.from_seed(1), SMALL)
    moving.render("CAM_FRONT", poses[0])
    first_window = moving.levels[0].center_xy.copy()
    for pose in poses[1:-1]:
        moving.render("CAM_FRONT", pose)
    assert not np.allclose(first_window, moving.levels[0].center_xy)  # the fine window moved on the way
    fresh = SceneRenderer(paint, front, RenderStyle.from_seed(1), SMALL)
    a, b = moving.render("CAM_FRONT", poses[-1]), fresh.render("CAM_FRONT", poses[-1])
    assert np.array_equal(a, b)


def test_resolution_is_configurable(scene):
    paint, _, drive = scene
    rig = Av2Rig(scale=0.1)
    camera = rig.camera("ring_front_center")
    assert (camera.width, camera.height) == (155, 205)
    image = SceneRenderer(paint, [camera], ground_z_m=-0.33).render("ring_front_center", drive.poses_at(np.array([1.0]))[0])
    assert image.shape == (205, 155, 3)


def test_strokes_and_stripes():
    line = np.array([[0.0, 0.0], [20.0, 0.0]])
    layer, strokes = mark_strokes(line, MarkType.DASHED_WHITE)
    assert layer == "white" and len(strokes) == 3  # dashes at 0, 9 and 18 m
    assert np.allclose([s[:, 0].min() for s in strokes], [0, 9, 18]) and np.allclose(strokes[0][:, 1].max(), 0.075)
    layer, strokes = mark_strokes(line, MarkType.DOUBLE_SOLID_YELLOW)
    assert layer == "yellow" and len(strokes) == 2 and np.allclose(sorted(s[:, 1].mean() for s in strokes), [-0.12, 0.12])
    stripes = crosswalk_stripes(np.array([[0.0, 0.0], [0.0, 7.2]]), np.array([[4.0, 0.0], [4.0, 7.2]]))
    assert len(stripes) == 5 and all(np.ptp(s[:, 1]) == pytest.approx(0.6) for s in stripes)


def test_bad_cameras_and_configs(scene):
    paint, cameras, _ = scene
    with pytest.raises(ValueError, match="image size"):
        PinholeCamera("cam", 0, 10, 1.0, 1.0, 0.0, 0.0, tuple(np.eye(4).ravel()))
    with pytest.raises(ValueError, match="16 values"):
        PinholeCamera("cam", 10, 10, 1.0, 1.0, 0.0, 0.0, (1.0,))
    with pytest.raises(ValueError, match="fine_res_m"):
        RenderConfig(fine_res_m=0.5)
    with pytest.raises(ValueError, match="too small"):
        RenderConfig(coarse_tiles=2)
    with pytest.raises(ValueError, match="not above the ground"):
        SceneRenderer(paint, cameras, ground_z_m=3.0)
    with pytest.raises(KeyError, match="unknown camera"):
        SceneRenderer(paint, cameras).render("CAM_TOP", np.eye(4))
