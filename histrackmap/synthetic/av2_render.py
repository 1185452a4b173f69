"""Render camera images for any AV2 log that has a vector map (e.g. a log shipped without sensors).

`render_av2_log(log_dir, out_root)` writes a complete sensor log under
`<out_root>/sensor/<split>/<log_id>/`: the source's poses, map and extrinsics copied, intrinsics
rescaled to the rendered size (zero distortion), and at every LiDAR sweep time (the pose rows on a
whole microsecond) one image per ring camera, rendered from the log map's paint with that camera's
real mounting, plus a ground-return sweep file. The flat ground sits at the median height of the
map's ground surface below the ego (about 0.33 m for AV2), so paint lands where the map says.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
from av2.map.map_api import ArgoverseStaticMap
from av2.utils.io import read_city_SE3_ego, read_ego_SE3_sensor, read_feather

from histrackmap.fileio import atomic_folder
from histrackmap.synthetic.av2_writer import EGO_HEIGHT_M, hash_seed, lidar_sweep_table
from histrackmap.synthetic.paint import paint_map_from_av2
from histrackmap.synthetic.render import (
    PinholeCamera,
    RenderConfig,
    RenderStyle,
    SceneRenderer,
    encode_jpeg,
)
from histrackmap.synthetic.rig import RING_CAMERAS, Av2Rig


def _ground_height_below_ego(log_dir: Path, static_map: ArgoverseStaticMap, pose_xyz: np.ndarray) -> float:
    """Ground z in the ego frame (negative): median over the poses, EGO_HEIGHT_M without a surface."""
    try:
        surface = ArgoverseStaticMap.from_map_dir(log_dir / "map", build_raster=True).raster_ground_height_layer
        ground = surface.get_ground_height_at_xy(pose_xyz)
        gaps = pose_xyz[:, 2] - ground
        gaps = gaps[np.isfinite(gaps)]
        if len(gaps):
            return -float(np.median(gaps))
    except (RuntimeError, FileNotFoundError, ValueError):
        pass
    return -EGO_HEIGHT_M


def render_av2_log(log_dir: Path, out_root: Path, *, split: str | None = None, scale: float = 0.2, every: int = 1,
                   style_seed: int | None = None, config: RenderConfig = RenderConfig(), jpeg_quality: int = 85,
                   overwrite: bool = False) -> Path:
    """Write the rendered copy of the log at `log_dir`; returns its folder. `every`: render every
    n-th sweep only (the others are dropped from the sensor folders)."""
    log_dir = Path(log_dir)
    log_id = log_dir.name
    split = split or log_dir.parent.name
    maps = sorted((log_dir / "map").glob("log_map_archive_*.json"))
    if len(maps) != 1:
        raise ValueError(f"{log_dir / 'map'}: expected one log_map_archive_*.json, found {len(maps)}")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    target = Path(out_root) / "sensor" / split / log_id
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists (pass overwrite=True to replace it)")
    with atomic_folder(target) as staging:
        _render(log_dir, staging, maps[0], scale, every, style_seed, config, jpeg_quality)
    return target


def _scaled_intrinsics(source: Path, scale: float) -> tuple[pa.Table, dict[str, np.ndarray], dict[str, tuple[int, int]]]:
    frame = read_feather(source)
    width = np.round(frame["width_px"].to_numpy() * scale).astype(np.uint16)
    height = np.round(frame["height_px"].to_numpy() * scale).astype(np.uint16)
    sx = width / frame["width_px"].to_numpy()
    sy = height / frame["height_px"].to_numpy()
    table = pa.table({
        "sensor_name": pa.array(frame["sensor_name"].tolist(), pa.string()),
        "fx_px": pa.array(frame["fx_px"].to_numpy() * sx, pa.float64()), "fy_px": pa.array(frame["fy_px"].to_numpy() * sy, pa.float64()),
        "cx_px": pa.array(frame["cx_px"].to_numpy() * sx, pa.float64()), "cy_px": pa.array(frame["cy_px"].to_numpy() * sy, pa.float64()),
        "k1": pa.array(np.zeros(len(frame)), pa.float64()), "k2": pa.array(np.zeros(len(frame)), pa.float64()),
        "k3": pa.array(np.zeros(len(frame)), pa.float64()),
        "height_px": pa.array(height, pa.uint16()), "width_px": pa.array(width, pa.uint16()),
    })
    Ks, sizes = {}, {}
    for i, name in enumerate(frame["sensor_name"].tolist()):
        Ks[name] = np.array([[table["fx_px"][i].as_py(), 0.0, table["cx_px"][i].as_py()],
                             [0.0, table["fy_px"][i].as_py(), table["cy_px"][i].as_py()], [0.0, 0.0, 1.0]])
        sizes[name] = (int(width[i]), int(height[i]))
    return table, Ks, sizes


def _render(log_dir: Path, folder: Path, map_path: Path, scale: float, every: int, style_seed: int | None,
            config: RenderConfig, jpeg_quality: int) -> None:
    (folder / "calibration").mkdir(parents=True)
    shutil.copytree(log_dir / "map", folder / "map")
    shutil.copyfile(log_dir / "city_SE3_egovehicle.feather", folder / "city_SE3_egovehicle.feather")
    shutil.copyfile(log_dir / "calibration" / "egovehicle_SE3_sensor.feather", folder / "calibration" / "egovehicle_SE3_sensor.feather")
    table, Ks, sizes = _scaled_intrinsics(log_dir / "calibration" / "intrinsics.feather", scale)
    feather.write_feather(table, folder / "calibration" / "intrinsics.feather", compression="uncompressed")

    ego_SE3_sensor = read_ego_SE3_sensor(log_dir)
    cameras = [PinholeCamera.from_matrices(name, *sizes[name], Ks[name], ego_SE3_sensor[name].transform_matrix)
               for name in RING_CAMERAS]
    poses = read_feather(log_dir / "city_SE3_egovehicle.feather")
    stamps = poses["timestamp_ns"].to_numpy()
    sweeps = np.sort(stamps[stamps % 1000 == 0])[::every]
    city_SE3_ego = read_city_SE3_ego(log_dir)
    static_map = ArgoverseStaticMap.from_json(map_path)
    pose_xyz = np.array([city_SE3_ego[int(t)].translation for t in sweeps])
    ground_z = _ground_height_below_ego(log_dir, static_map, pose_xyz)
    style = RenderStyle.from_seed(hash_seed(log_dir.name) if style_seed is None else style_seed)
    renderer = SceneRenderer(paint_map_from_av2(static_map), cameras, style, config, ground_z_m=ground_z)
    for name in RING_CAMERAS:
        (folder / "sensors" / "cameras" / name).mkdir(parents=True)
    lidar_dir = folder / "sensors" / "lidar"
    lidar_dir.mkdir(parents=True)
    rng = np.random.default_rng([hash_seed(log_dir.name), 0x11DA])
    rig = Av2Rig(scale)
    for k, ns in enumerate(sweeps.tolist()):
        pose = city_SE3_ego[int(ns)].transform_matrix
        for index, name in enumerate(RING_CAMERAS):
            image = renderer.render(name, pose, noise_seed=k * len(RING_CAMERAS) + index)
            (folder / "sensors" / "cameras" / name / f"{ns}.jpg").write_bytes(encode_jpeg(image, jpeg_quality))
        feather.write_feather(lidar_sweep_table(rig, rng), lidar_dir / f"{ns}.feather", compression="uncompressed")
