"""AV2 extractor: MapTracker reference reproduction, frames table, splits, bad input, keyframe rules."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
from av2.utils.io import read_city_SE3_ego, read_feather
from scipy.optimize import linear_sum_assignment
from shapely.geometry import LineString

from data_specs.common import points_to_list, poses_to_numpy
from histrackmap.datasets import api, av2
from histrackmap.datasets.av2_log import RING_CAMERAS, Av2Log, select_keyframes, synchronised_sweeps
from histrackmap.datasets.base import DatasetError, ExtractConfig
from histrackmap.types import MapClass

LOG_ID = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


@pytest.fixture(scope="module")
def extracted(av2_dataroot):
    scene = api.list_scenes("av2", av2_dataroot, "val")[0]
    return api.extract_scene("av2", av2_dataroot, scene, "val")


def eval_gt(points: np.ndarray) -> np.ndarray:
    """docs/data.md: eval GT = simplify(0.2, preserve_topology=True) of the stored geometry."""
    return np.asarray(LineString(points).simplify(0.2, preserve_topology=True).coords)


def instances_by_frame(gt: pa.Table, n_frames: int) -> list[dict[int, list[np.ndarray]]]:
    frame = gt.column("frame_index").to_numpy()
    cls = gt.column("class_id").to_numpy()
    points = points_to_list(gt.column("points"))
    out = [{c: [] for c in (0, 1, 2)} for _ in range(n_frames)]
    for f, c, p in zip(frame, cls, points):
        out[f][int(c)].append(p)
    return out


def pair_max_error(mine: list[np.ndarray], theirs: list[np.ndarray]) -> float:
    """Largest point distance after pairing instances one to one (same point counts required)."""
    cost = np.full((len(mine), len(theirs)), 1e9)
    for i, a in enumerate(mine):
        for j, b in enumerate(theirs):
            if a.shape == b.shape:
                cost[i, j] = np.abs(a - b).max()
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].max()) if len(rows) else 0.0


# ---- the MapTracker reference --------------------------------------------------------------------
def test_keyframe_timestamps_match_reference(extracted, av2_reference):
    ours = extracted.frames.column("timestamp_ns").to_pylist()
    theirs = [f["timestamp_ns"] for f in av2_reference["frames"]]
    assert len(ours) == 40
    assert ours == theirs


def test_instances_match_reference_per_frame_and_class(extracted, av2_reference):
    frames = av2_reference["frames"]
    ours = instances_by_frame(extracted.gt_instances, len(frames))
    worst = 0.0
    for k, frame in enumerate(frames):
        for c in (0, 1, 2):
            theirs = [np.asarray(g["points"]) for g in frame["gt"] if g["label"] == c]
            mine = [eval_gt(p) for p in ours[k][c]]
            assert len(mine) == len(theirs), f"frame {k} class {MapClass(c).label}"
            worst = max(worst, pair_max_error(mine, theirs))
    assert worst < 1e-6
    assert sum(len(f["gt"]) for f in frames) == extracted.gt_instances.num_rows


def test_ped_crossings_are_closed_and_boundaries_inside_the_shrunk_roi(extracted):
    gt = extracted.gt_instances
    cls = gt.column("class_id").to_numpy()
    points = points_to_list(gt.column("points"))
    for c, p in zip(cls, points):
        if c == MapClass.PED_CROSSING:
            assert np.array_equal(p[0], p[-1])
            assert np.all(np.abs(p[:, 0]) <= 30.0) and np.all(np.abs(p[:, 1]) <= 15.0)
        if c == MapClass.BOUNDARY:
            assert np.all(np.abs(p[:, 0]) <= 29.8 + 1e-9) and np.all(np.abs(p[:, 1]) <= 14.8 + 1e-9)


def test_frames_table_poses_location_and_cameras(extracted, av2_dataroot):
    frames = extracted.frames
    log_dir = av2_dataroot / "sensor" / "val" / LOG_ID
    poses = read_city_SE3_ego(log_dir)
    l2g = poses_to_numpy(frames.column("local2global"))
    e2g = poses_to_numpy(frames.column("ego2global"))
    for k, ts in enumerate(frames.column("timestamp_ns").to_pylist()):
        np.testing.assert_array_equal(l2g[k], poses[ts].transform_matrix)
    np.testing.assert_array_equal(l2g, e2g)
    assert set(frames.column("location").to_pylist()) == {"PIT"}
    assert frames.column("frame_index").to_pylist() == list(range(40))
    assert frames.column("sample_token").to_pylist()[0] == f"{LOG_ID}_315973157959879000"

    intrinsics = read_feather(log_dir / "calibration" / "intrinsics.feather").set_index("sensor_name")
    first = frames.slice(0, 1).to_pylist()[0]
    assert [c["name"] for c in first["cameras"]] == list(RING_CAMERAS)
    for cam in first["cameras"]:
        row = intrinsics.loc[cam["name"]]
        k = np.asarray(cam["intrinsics"]).reshape(3, 3)
        np.testing.assert_array_equal(k, [[row.fx_px, 0, row.cx_px], [0, row.fy_px, row.cy_px], [0, 0, 1]])
        assert (cam["width"], cam["height"]) == (row.width_px, row.height_px)
        # no images in this log: the image time is the sweep time
        assert cam["timestamp_ns"] == first["timestamp_ns"]
        assert cam["image_path"] == (f"sensor/val/{LOG_ID}/sensors/cameras/{cam['name']}/"
                                     f"{first['timestamp_ns']}.jpg")
        assert np.asarray(cam["cam2ego"]).reshape(4, 4)[3].tolist() == [0, 0, 0, 1]


def test_splits(av2_dataroot):
    assert [s.scene_id for s in api.list_scenes("av2", av2_dataroot, "val")] == [LOG_ID]
    # the shared log lives in sensor/val but belongs to StreamMapNet's newsplit train list
    assert [s.scene_id for s in api.list_scenes("av2", av2_dataroot, "newsplit_train")] == [LOG_ID]
    assert api.list_scenes("av2", av2_dataroot, "newsplit_val") == []
    assert api.list_scenes("av2", av2_dataroot, "oldsplit_val") == []
    with pytest.raises(DatasetError, match="train"):
        api.list_scenes("av2", av2_dataroot, "train")
    info = api.list_scenes("av2", av2_dataroot, "newsplit_train")[0]
    assert info.n_frames == 40 and info.location == "PIT"
    assert f"sensor/val/{LOG_ID}/city_SE3_egovehicle.feather" in info.files


def test_roi_100x50_keeps_more_and_stays_inside(av2_dataroot, extracted):
    from histrackmap.types import ROI_100X50

    scene = api.list_scenes("av2", av2_dataroot, "val")[0]
    wide = api.extract_scene("av2", av2_dataroot, scene, "val", ExtractConfig(roi=ROI_100X50))
    assert wide.gt_instances.num_rows > extracted.gt_instances.num_rows
    cls = wide.gt_instances.column("class_id").to_numpy()
    points = points_to_list(wide.gt_instances.column("points"))
    crossings_and_boundaries = np.concatenate([p for p, c in zip(points, cls) if c != MapClass.DIVIDER])
    assert np.all(np.abs(crossings_and_boundaries).max(axis=0) <= [50.0, 25.0])
    # dividers are clipped in the city frame before the (tilted) move to the ego frame, as
    # MapTracker does: their ends land within centimetres of the ROI edge, either side
    dividers = np.concatenate([p for p, c in zip(points, cls) if c == MapClass.DIVIDER])
    assert np.all(np.abs(dividers).max(axis=0) <= [50.05, 25.05])


# ---- bad input ----------------------------------------------------------------------------------
def copy_log(av2_dataroot: Path, root: Path, log_id: str = LOG_ID, folder: str = "val") -> Path:
    """Copy the shared log (map JSON, poses, calibration) to `root/sensor/<folder>/<log_id>`."""
    source = av2_dataroot / "sensor" / "val" / LOG_ID
    target = root / "sensor" / folder / log_id
    (target / "map").mkdir(parents=True)
    shutil.copytree(source / "calibration", target / "calibration")
    shutil.copy(source / "city_SE3_egovehicle.feather", target)
    map_file = next((source / "map").glob("log_map_archive_*.json"))
    shutil.copy(map_file, target / "map" / map_file.name.replace(LOG_ID, log_id))
    return target


def rewrite_poses(log_dir: Path, change) -> None:  # noqa: ANN001 - callable on the pandas frame
    path = log_dir / "city_SE3_egovehicle.feather"
    table = read_feather(path)
    change(table)
    path.chmod(0o644)
    feather.write_feather(pa.Table.from_pandas(table, preserve_index=False), path)


def extract(root: Path, log_id: str = LOG_ID, split: str = "val"):  # noqa: ANN201
    scene = next(s for s in av2.list_scenes(root, split) if s.scene_id == log_id)
    return av2.extract_scene(root, scene, split)


def test_missing_map_file(av2_dataroot, tmp_path):
    log_dir = copy_log(av2_dataroot, tmp_path)
    for f in (log_dir / "map").glob("*.json"):
        f.unlink()
    with pytest.raises(DatasetError) as error:
        extract(tmp_path)
    assert error.value.scene_id == LOG_ID
    assert error.value.path == str(log_dir / "map")
    assert error.value.field_name == "log_map_archive_*.json"


def test_truncated_map_json(av2_dataroot, tmp_path):
    log_dir = copy_log(av2_dataroot, tmp_path)
    map_file = next((log_dir / "map").glob("*.json"))
    map_file.chmod(0o644)
    map_file.write_text(map_file.read_text()[:5000])
    with pytest.raises(DatasetError, match="truncated") as error:
        extract(tmp_path)
    assert error.value.path == str(map_file) and error.value.scene_id == LOG_ID
    assert error.value.field_name == "JSON document"


def test_map_json_without_lane_segments(av2_dataroot, tmp_path):
    import json

    log_dir = copy_log(av2_dataroot, tmp_path)
    map_file = next((log_dir / "map").glob("*.json"))
    data = json.loads(map_file.read_text())
    del data["lane_segments"]
    map_file.chmod(0o644)
    map_file.write_text(json.dumps(data))
    with pytest.raises(DatasetError) as error:
        extract(tmp_path)
    assert error.value.field_name == "lane_segments" and error.value.path == str(map_file)


def test_nan_in_a_pose(av2_dataroot, tmp_path):
    log_dir = copy_log(av2_dataroot, tmp_path)

    def damage(table):  # noqa: ANN001
        table.loc[100, "tx_m"] = np.nan

    rewrite_poses(log_dir, damage)
    bad_ts = int(read_feather(log_dir / "city_SE3_egovehicle.feather")["timestamp_ns"].iloc[100])
    with pytest.raises(DatasetError, match=str(bad_ts)) as error:
        extract(tmp_path)
    assert error.value.field_name == "tx_m"
    assert error.value.path == str(log_dir / "city_SE3_egovehicle.feather")
    assert error.value.scene_id == LOG_ID


def test_log_with_no_keyframes(av2_dataroot, tmp_path):
    log_dir = copy_log(av2_dataroot, tmp_path)

    def shift(table):  # noqa: ANN001 - no pose row at a whole microsecond any more
        ts = table["timestamp_ns"].to_numpy()
        table["timestamp_ns"] = np.where(ts % 1000 == 0, ts + 1, ts)

    rewrite_poses(log_dir, shift)
    (info,) = av2.list_scenes(tmp_path, "val")
    assert info.n_frames == 0  # still listed; extracting it says why
    with pytest.raises(DatasetError, match="no keyframes") as error:
        av2.extract_scene(tmp_path, info, "val")
    assert error.value.field_name == "timestamp_ns" and error.value.scene_id == LOG_ID


def test_one_bad_log_does_not_affect_another(av2_dataroot, tmp_path):
    other = "00000000-0000-0000-0000-000000000000"
    copy_log(av2_dataroot, tmp_path)
    bad = copy_log(av2_dataroot, tmp_path, log_id=other)
    for f in (bad / "map").glob("*.json"):
        f.unlink()
    scenes = av2.list_scenes(tmp_path, "val")
    assert [s.scene_id for s in scenes] == sorted([other, LOG_ID])
    good = av2.extract_scene(tmp_path, next(s for s in scenes if s.scene_id == LOG_ID), "val")
    assert good.frames.num_rows == 40
    with pytest.raises(DatasetError, match=other):
        av2.extract_scene(tmp_path, next(s for s in scenes if s.scene_id == other), "val")


def test_missing_log_and_calibration(av2_dataroot, tmp_path):
    log_dir = copy_log(av2_dataroot, tmp_path)
    scene = av2.list_scenes(tmp_path, "val")[0]
    (log_dir / "calibration" / "intrinsics.feather").unlink()
    with pytest.raises(DatasetError) as error:
        av2.extract_scene(tmp_path, scene, "val")
    assert error.value.field_name == "intrinsics.feather"
    shutil.rmtree(log_dir)
    with pytest.raises(DatasetError, match="log not found"):
        av2.extract_scene(tmp_path, scene, "val")


# ---- keyframe rules -------------------------------------------------------------------------------
def test_synchronised_sweeps_by_hand():
    lidar = np.array([1_000, 2_000, 3_000, 4_000]) * 1_000_000  # ns
    ms = 1_000_000
    cams = {name: lidar + 10 * ms for name in RING_CAMERAS}
    cams["ring_side_left"] = np.array([1_000 + 25, 2_000 + 26, 3_000 - 25, 4_000 + 100]) * ms
    kept, images = synchronised_sweeps(lidar, cams, 25 * ms)
    assert kept.tolist() == [1_000 * ms, 3_000 * ms]  # 25 ms is within, 26 ms and 100 ms are not
    side = RING_CAMERAS.index("ring_side_left")
    assert images[:, side].tolist() == [1_025 * ms, 2_975 * ms]
    # equidistant images: the earlier one (av2's argmin over sorted times)
    kept, images = synchronised_sweeps(np.array([100]), {n: np.array([90, 110]) for n in RING_CAMERAS}, 25)
    assert images.tolist() == [[90] * 7]
    # a camera without images rules every sweep out
    assert len(synchronised_sweeps(lidar, {n: lidar for n in RING_CAMERAS[:-1]}, 25 * ms)[0]) == 0


def write_sensor_files(log_dir: Path, lidar_ns: np.ndarray, camera_offsets_ns: dict[str, np.ndarray]) -> None:
    (log_dir / "sensors" / "lidar").mkdir(parents=True)
    for ts in lidar_ns:
        (log_dir / "sensors" / "lidar" / f"{ts}.feather").touch()
    for name in RING_CAMERAS:
        folder = log_dir / "sensors" / "cameras" / name
        folder.mkdir(parents=True)
        for ts in lidar_ns + camera_offsets_ns.get(name, 0):
            (folder / f"{ts}.jpg").touch()


def test_keyframes_from_sensor_files_camera_filter_then_every_4th(av2_dataroot, tmp_path):
    log_dir = copy_log(av2_dataroot, tmp_path)
    pose_ts = np.sort(read_feather(log_dir / "city_SE3_egovehicle.feather")["timestamp_ns"].to_numpy())
    lidar = pose_ts[pose_ts % 1000 == 0][:30]
    ms = 1_000_000
    offsets = {name: np.full(len(lidar), 5 * ms) for name in RING_CAMERAS}
    late = np.array([1, 2, 7, 20])  # sweeps whose rear-left image is 30 ms late
    offsets["ring_rear_left"][late] = 30 * ms
    offsets["ring_front_center"][3] = -25 * ms  # exactly 25 ms early: still synchronised
    write_sensor_files(log_dir, lidar, offsets)

    eligible = np.delete(np.arange(30), late)
    expected = lidar[eligible[::4]]  # every 4th eligible sweep, starting with the first
    frames = extract(tmp_path).frames
    assert frames.column("timestamp_ns").to_pylist() == expected.tolist()
    cams = frames.column("cameras").to_pylist()
    for k, i in enumerate(eligible[::4]):
        for c, cam in enumerate(cams[k]):
            assert cam["timestamp_ns"] == lidar[i] + offsets[RING_CAMERAS[c]][i]
            assert cam["image_path"].endswith(f"/{cam['name']}/{cam['timestamp_ns']}.jpg")
            assert (tmp_path / cam["image_path"]).is_file()


def test_keyframes_from_poses_interval_and_explicit_list(av2_dataroot, tmp_path):
    log_dir = copy_log(av2_dataroot, tmp_path)
    log = Av2Log(tmp_path, "val", LOG_ID)
    pose_ts = read_feather(log_dir / "city_SE3_egovehicle.feather")["timestamp_ns"].to_numpy()
    sweeps = np.unique(pose_ts[pose_ts % 1000 == 0])
    assert len(sweeps) == 159
    for interval in (1, 4, 7):
        keyframes = select_keyframes(log, interval=interval, camera_sync_ns=25_000_000)
        assert keyframes.timestamps_ns.tolist() == sweeps[::interval].tolist()
        assert not keyframes.from_sensor_files
    chosen = (int(sweeps[50]), int(sweeps[3]))
    keyframes = select_keyframes(log, interval=4, camera_sync_ns=25_000_000, frame_list_ns=chosen)
    assert keyframes.timestamps_ns.tolist() == sorted(chosen)


def test_oldsplit_frames_option_needs_the_log_in_the_list(av2_dataroot):
    scene = api.list_scenes("av2", av2_dataroot, "val")[0]
    with pytest.raises(DatasetError, match="oldsplit"):
        api.extract_scene("av2", av2_dataroot, scene, "val", ExtractConfig(oldsplit_frames=True))


def test_map_without_elements_gives_frames_and_no_instances(av2_dataroot, tmp_path):
    import json

    log_dir = copy_log(av2_dataroot, tmp_path)
    map_file = next((log_dir / "map").glob("*.json"))
    data = json.loads(map_file.read_text())
    for section in ("lane_segments", "drivable_areas", "pedestrian_crossings"):
        data[section] = {}
    map_file.chmod(0o644)
    map_file.write_text(json.dumps(data))
    result = extract(tmp_path)
    assert result.frames.num_rows == 40 and result.gt_instances.num_rows == 0
