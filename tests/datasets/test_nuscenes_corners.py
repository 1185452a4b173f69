"""nuScenes crossings cut by an ROI corner: MapTracker's outlines, to the vertex (issue 13).

Inputs reconstructed from the demo nuScenes dataroot (`pipelines demo-data`, seed 0): the eleven
crossing polygons near the frames below (global metres) and the frames' ego poses; LIDAR_TOP is the
rig's default calibration (`NUSCENES_LIDAR_TOP`). Expected outlines (local frame, metres, 3
decimals): MapTracker's own code path on the same inputs (its `VectorizedLocalMap` crossing
extraction with the devkit, under Shapely 2.0.7); the issue's figures (2 decimals, from
MapTracker's converter and dataset under Shapely 1.8.5 and 2) agree. Before the fix our extractor
added the corner in scene-0798 and scene-0446, dropped it in scene-0128, cut a different chord in
scene-0422 at 17.3 s and started the outlines at other vertices.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer
from pyquaternion import Quaternion

from data_specs.common import points_to_list, poses_to_numpy
from histrackmap.datasets import nuscenes as nusc_extract
from histrackmap.datasets.contours import polygons_of
from histrackmap.datasets.nuscenes_map import LocationLayers, patch_angle_deg, to_patch_frame
from histrackmap.synthetic.nuscenes_map_writer import MapPolygon, NuScenesMapGeometry
from histrackmap.synthetic.nuscenes_rig import CameraRig, EgoPose
from histrackmap.synthetic.nuscenes_writer import NuScenesDatasetSpec, NuScenesSceneSpec, write_nuscenes_dataroot
from histrackmap.types import MapClass

CROSSINGS = (
    [[870.3624780868381, 463.9713375965768], [876.9681901542824, 462.53531249859935],
     [876.1184711613963, 458.6266071332477], [869.512759093952, 460.06263223122517]],
    [[860.561283490571, 487.9525273780684], [861.075039839159, 469.5396934187267],
     [857.0765959826244, 469.4281285221821], [856.5628396340364, 487.8409624815238]],
    [[870.38992268044, 495.3833493983951], [883.187082542869, 495.6529777638143],
     [883.1028236786756, 499.6520902208233], [870.3056638162466, 499.38246185540413]],
    [[722.4056884757707, 622.9114862309046], [720.2323323716727, 635.525626044811],
     [724.1742510635185, 636.2047998273417], [726.3476071676165, 623.5906600134354]],
    [[688.923543045186, 633.7231743197981], [686.7790493497516, 621.3273061860108],
     [682.837596842983, 622.0091801750201], [684.9820905384173, 634.4050483088074]],
    [[391.2907235016514, 467.778150374707], [408.05105181172405, 464.48910873030985],
     [407.2807844476966, 460.56397329469564], [390.52045613762397, 463.8530149390928]],
    [[416.8283032829769, 496.0303865581255], [418.9569961259111, 486.0856609822013],
     [422.8683926159501, 486.92290497155597], [420.7396997730159, 496.86763054748013]],
    [[390.2481923028731, 504.999405583757], [411.5082591115944, 503.6957341187371],
     [411.7530800439925, 507.68823492788664], [390.49301323527123, 508.9919063929065]],
    [[697.4825958365954, 443.3644592801977], [711.3198007084153, 444.4535696213868],
     [711.6336653600548, 440.4659025113522], [697.7964604882349, 439.3767921701631]],
    [[732.2392365355361, 484.3720754806292], [732.7529928841241, 465.9592415212875],
     [736.7514367406586, 466.0708064178321], [736.2376803920706, 484.4836403771738]],
    [[690.626163561211, 505.0237558155694], [707.5634462920403, 504.72035229556565],
     [707.6350882093966, 508.7197106735655], [690.6978054785673, 509.02311419356926]],
)

# (scene, keyframe time in us, ego x, y, ego rotation (w, x, y, z), MapTracker's crossings of that frame)
FRAMES = (
    ("scene-0798", 1533169819372770, 872.2249032742262, 466.452158645859, (0.7840113987113709, 0, 0, -0.6207464270462133),
     # the corner (-30, 15) dropped: 2.6 m^2 (ours had 15.8 m^2)
     [[[-6.527, -10.131], [-24.559, -6.372], [-25.375, -10.288], [-7.343, -14.047], [-6.527, -10.131]],
      [[3.964, 3.71], [1.039, -2.384], [4.645, -4.115], [7.57, 1.98], [3.964, 3.71]],
      [[-30.0, 5.014], [-29.515, 4.909], [-27.339, 15.0], [-30.0, 5.014]]]),
    ("scene-0446", 1533160817452947, 717.0765943487279, 623.173007477907, (0.9817979019995909, 0, 0, 0.18992861719393853),
     # the corner (-30, 15) dropped
     [[[6.612, 10.271], [3.899, -2.238], [7.808, -3.086], [10.521, 9.423], [6.612, 10.271]],
      [[-30.0, 9.818], [-29.724, 9.647], [-26.402, 15.0], [-30.0, 9.818]]]),
    ("scene-0128", 1533151810816691, 387.1892480536789, 437.32013162565426, (0.6375964008260829, 0, 0, -0.7703705794315),
     # the reverse: the corner (-30, 15) kept
     [[[-30.0, -1.613], [-27.635, -1.631], [-27.506, 15.0], [-30.0, 15.0], [-30.0, -1.613]]]),
    ("scene-0422", 1533159013327897, 704.192985530134, 459.7283132150453, (0.9972376990606362, 0, 0, 0.07427631905424488),
     # corner (30, 15) kept, the outline starting at (29.849, 15)
     [[[29.849, 15.0], [28.228, 1.874], [30.0, 1.655], [30.0, 15.0], [29.849, 15.0]]]),
    ("scene-0422", 1533159017327217, 716.6461487418526, 476.1168613279877, (0.6625057543853211, 0, 0, 0.7490568238834331),
     # corner (30, 15) dropped: the chord from (29.934, 15) to (30, 5.256)
     [[[29.934, 15.0], [28.566, 5.462], [30.0, 5.256], [29.934, 15.0]]]),
    ("scene-0422", 1533159018826962, 713.2724229612215, 483.8359934780443, (0.42099275460309726, 0, 0, 0.9070640002622177),
     # no corner; the start vertices and the merged outline as MapTracker's
     [[[-15.962, -15.0], [-12.964, -15.0], [-12.808, -14.806], [-27.179, -3.283], [-29.681, -6.403], [-18.96, -15.0],
       [-15.962, -15.0]],
      [[30.0, 3.438], [29.864, 3.558], [18.673, -9.159], [21.676, -11.802], [30.0, -2.343], [30.0, 3.438]]]),
)


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scenes: dict[str, list[EgoPose]] = {}
    for name, t_us, x, y, rotation, _ in FRAMES:
        scenes.setdefault(name, []).append(EgoPose(t_us, (x, y, 0.0), rotation))
    geometry = NuScenesMapGeometry(ped_crossings=tuple(MapPolygon(np.array(c)) for c in CROSSINGS))
    spec = NuScenesDatasetSpec("boston-seaport", geometry,
                               tuple(NuScenesSceneSpec(name, tuple(poses)) for name, poses in scenes.items()),
                               CameraRig.nuscenes_default(32, 18), "v1.0-trainval")
    return write_nuscenes_dataroot(tmp_path_factory.mktemp("corners") / "nuscenes", spec)


@pytest.fixture(scope="module")
def extracted(dataroot: Path) -> dict[tuple[str, int], list[np.ndarray]]:
    """Our crossings per (scene, keyframe time in us)."""
    out = {}
    for name in dict.fromkeys(f[0] for f in FRAMES):
        info = nusc_extract.SceneInfo("nuscenes", name, "boston-seaport", 0, ())
        scene = nusc_extract.extract_scene(dataroot, info, "val")
        gt = scene.gt_instances
        points = points_to_list(gt.column("points"))
        frames = gt.column("frame_index").to_numpy()
        classes = gt.column("class_id").to_numpy()
        for k, t_ns in enumerate(scene.frames.column("timestamp_ns").to_pylist()):
            out[name, t_ns // 1000] = [points[i] for i in np.flatnonzero((frames == k) & (classes == MapClass.PED_CROSSING))]
    return out


@pytest.mark.parametrize("frame", FRAMES, ids=[f"{f[0]}@{f[1]}" for f in FRAMES])
def test_crossings_match_maptracker_vertex_for_vertex(extracted, frame):
    name, t_us, *_, expected = frame
    ours = extracted[name, t_us]
    assert [len(c) for c in ours] == [len(c) for c in expected]
    for outline, want in zip(ours, expected):
        np.testing.assert_allclose(outline, want, atol=6e-4)


def test_patch_frame_polygons_are_the_devkits_bit_for_bit(dataroot):
    """`to_patch_frame` of our clipped crossings == the devkit's `_get_layer_polygon`, exactly."""
    nusc_map = NuScenesMap(str(dataroot), "boston-seaport")
    layers = LocationLayers.from_map(nusc_map)
    explorer = NuScenesMapExplorer(nusc_map)
    lidar = CameraRig.nuscenes_default(32, 18).lidar.ego_SE3_lidar
    for _, _, x, y, rotation, _ in FRAMES:
        global_SE3_ego = np.eye(4)
        global_SE3_ego[:3, :3] = Quaternion(rotation).rotation_matrix
        global_SE3_ego[:3, 3] = (x, y, 0.0)
        global_SE3_lidar = global_SE3_ego @ lidar
        xy, angle = (float(global_SE3_lidar[0, 3]), float(global_SE3_lidar[1, 3])), patch_angle_deg(global_SE3_lidar)
        patch = NuScenesMapExplorer.get_patch_coord((*xy, 60.0, 30.0), angle)
        ours = [np.asarray(p.exterior.coords) for g in layers.ped_crossings.clipped(patch)
                for p in polygons_of(to_patch_frame(g, xy, angle))]
        devkit = [np.asarray(p.exterior.coords) for g in explorer._get_layer_polygon((*xy, 60.0, 30.0), angle, "ped_crossing")
                  for p in g.geoms]
        assert len(ours) == len(devkit) > 0
        for a, b in zip(ours, devkit):
            assert np.array_equal(a, b)


def test_patch_angle_is_the_devkits_yaw_in_degrees():
    # a yaw of 100 deg about z: quaternion_yaw of the matrix's quaternion, /pi*180
    transform = np.eye(4)
    transform[:3, :3] = Quaternion(axis=[0, 0, 1], degrees=100.0).rotation_matrix
    assert patch_angle_deg(transform) == pytest.approx(100.0, abs=1e-12)
    assert patch_angle_deg(np.diag([-1.0, -1.0, 1.0, 1.0])) == pytest.approx(180.0, abs=1e-12)


def test_poses_are_pyquaternions_matrices_bit_for_bit(tmp_path: Path):
    """A rotation record whose norm is 1 + 2e-16: pyquaternion uses it as it is, as MapTracker's converter."""
    half = math.radians(40.0) / 2
    rotation = (math.cos(half) * (1 + 2e-16), 0.0, 0.0, math.sin(half) * (1 + 2e-16))
    raw = np.asarray(rotation)
    # the test can fail: dividing by the norm first would change the matrix's bits
    assert not np.array_equal(Quaternion(raw).rotation_matrix, Quaternion(raw / np.linalg.norm(raw)).rotation_matrix)
    geometry = NuScenesMapGeometry(ped_crossings=(MapPolygon(np.array(CROSSINGS[0])),))
    spec = NuScenesDatasetSpec("boston-seaport", geometry,
                               (NuScenesSceneSpec("scene-0798", (EgoPose(1533169819372770, (872.0, 466.0, 0.0), rotation),)),),
                               CameraRig.nuscenes_default(32, 18), "v1.0-trainval")
    root = write_nuscenes_dataroot(tmp_path / "nuscenes", spec)
    scene = nusc_extract.extract_scene(root, nusc_extract.SceneInfo("nuscenes", "scene-0798", "boston-seaport", 0, ()), "val")
    ego2global = poses_to_numpy(scene.frames.column("ego2global"))[0]
    assert np.array_equal(ego2global[:3, :3], Quaternion(raw).rotation_matrix)
