"""Write a synthetic drive as an AV2 sensor-dataset log folder, in AV2's own file formats.

`<root>/sensor/<split>/<log_id>/`:
- `city_SE3_egovehicle.feather`: ego poses (timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m) at
  every LiDAR sweep (whole microseconds, 10 Hz) and every camera exposure;
- `calibration/egovehicle_SE3_sensor.feather` (11 sensors) and `calibration/intrinsics.feather`
  (9 cameras, zero distortion), with the columns and dtypes of the real files;
- `map/log_map_archive_<log_id>____<CITY>_city_<n>.json` (lane_segments, pedestrian_crossings,
  drivable_areas of the world around the drive), `<log_id>___img_Sim2_city.json` and
  `<log_id>_ground_height_surface____<CITY>.npy` (flat ground, 1 m cells);
- `sensors/cameras/<ring camera>/<ns>.jpg` (rendered, each within 8 ms of its sweep) and
  `sensors/lidar/<ns>.feather` (ground returns of the up LiDAR, float16 x y z in the ego frame).
The road is flat at city z = 0 and the ego origin (rear axle) 0.33 m above it, as in AV2.

The folder is written beside its final place and renamed into it, so a failure leaves nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import shapely
from shapely.geometry import LineString, Polygon

from histrackmap.fileio import atomic_folder
from histrackmap.synthetic.elements import Crosswalk, DrivablePatch, LaneSegment
from histrackmap.synthetic.paint import PaintMap, paint_map_from_world
from histrackmap.synthetic.render import (
    RenderConfig,
    RenderStyle,
    SceneRenderer,
    encode_jpeg,
)
from histrackmap.synthetic.rig import (
    RING_CAMERAS,
    STEREO_CAMERAS,
    Av2Rig,
    matrix_to_quat_wxyz,
)
from histrackmap.synthetic.route import Drive
from histrackmap.synthetic.world import World

SWEEP_PERIOD_NS = 100_000_000
EGO_HEIGHT_M = 0.33  # AV2's ego frame origin (rear axle) above the road surface
CAMERA_OFFSETS_NS = {  # exposure time after the sweep time, per ring camera (not whole microseconds)
    "ring_front_center": 1_201_317, "ring_front_left": -3_422_881, "ring_front_right": 4_870_403,
    "ring_rear_left": -6_910_529, "ring_rear_right": 6_577_051, "ring_side_left": -5_148_223,
    "ring_side_right": 3_033_691,
}
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class Av2LogSpec:
    log_id: str
    split: str = "val"
    city: str = "PIT"
    city_map_id: int = 70000
    n_sweeps: int = 150  # 15 s at 10 Hz
    start_timestamp_ns: int = 315_970_000_000_000_000
    map_margin_m: float = 120.0
    jpeg_quality: int = 85
    lidar_points: bool = True

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"AV2 split folder must be one of {SPLITS}, got {self.split!r}")
        if not self.log_id or "/" in self.log_id or "_" in self.log_id:
            raise ValueError(f"bad AV2 log id {self.log_id!r} (a uuid-like string without '/' or '_')")
        if self.n_sweeps < 1:
            raise ValueError(f"Av2LogSpec.n_sweeps must be >= 1, got {self.n_sweeps}")
        if self.start_timestamp_ns % 1000:
            raise ValueError("Av2LogSpec.start_timestamp_ns must be a whole microsecond (LiDAR sweep times are)")
        if not (len(self.city) == 3 and self.city.isupper()):
            raise ValueError(f"AV2 city codes are three capitals (e.g. PIT), got {self.city!r}")

    @property
    def duration_s(self) -> float:
        """Drive time the log needs (last sweep plus the latest camera offset)."""
        return ((self.n_sweeps - 1) * SWEEP_PERIOD_NS + max(CAMERA_OFFSETS_NS.values()) + 1_000_000) / 1e9


def sweep_timestamps_ns(spec: Av2LogSpec) -> np.ndarray:
    """10 Hz sweep times, whole microseconds, with a deterministic sub-millisecond jitter."""
    k = np.arange(spec.n_sweeps, dtype=np.int64)
    jitter_us = (k * 7919 + 13) % 401 - 200  # |jitter| <= 0.2 ms
    return spec.start_timestamp_ns + k * SWEEP_PERIOD_NS + jitter_us * 1000


def camera_timestamps_ns(sweeps_ns: np.ndarray, camera: str) -> np.ndarray:
    k = np.arange(len(sweeps_ns), dtype=np.int64)
    jitter_ns = ((k * 104_729 + 31) % 600_001) - 300_000
    return sweeps_ns + CAMERA_OFFSETS_NS[camera] + jitter_ns


def _points_json(points: np.ndarray) -> list[dict]:
    return [{"x": round(float(x), 3), "y": round(float(y), 3), "z": 0.0} for x, y in points]


def map_archive(lanes: list[LaneSegment], crosswalks: list[Crosswalk], patches: list[DrivablePatch]) -> dict:
    """The AV2 log map JSON of these elements (ids refer only to lanes in `lanes`)."""
    present = {lane.id for lane in lanes}

    def keep(value: int | None) -> int | None:
        return value if value in present else None

    lane_json = {}
    for lane in lanes:
        lane_json[str(lane.id)] = {
            "id": lane.id, "is_intersection": lane.is_intersection, "lane_type": "VEHICLE",
            "left_lane_boundary": _points_json(lane.left_boundary), "left_lane_mark_type": lane.left_mark.value,
            "right_lane_boundary": _points_json(lane.right_boundary), "right_lane_mark_type": lane.right_mark.value,
            "successors": [s for s in lane.successors if s in present],
            "predecessors": [p for p in lane.predecessors if p in present],
            "right_neighbor_id": keep(lane.right_neighbor_id), "left_neighbor_id": keep(lane.left_neighbor_id),
        }
    crossing_json = {str(c.id): {"edge1": _points_json(c.edge1), "edge2": _points_json(c.edge2), "id": c.id}
                     for c in crosswalks}
    area_json = {str(p.id): {"area_boundary": _points_json(p.polygon), "id": p.id} for p in patches}
    return {"pedestrian_crossings": crossing_json, "lane_segments": lane_json, "drivable_areas": area_json}


def crop_world(world: World, trajectory_xy: np.ndarray, margin_m: float) -> tuple[list, list, list]:
    """Whole roads and junctions (blocks) within `margin_m` of the trajectory."""
    zone = LineString(trajectory_xy).buffer(margin_m) if len(trajectory_xy) > 1 else shapely.Point(trajectory_xy[0]).buffer(margin_m)
    blocks = {p.block_id for p in world.patches if zone.intersects(Polygon(p.polygon))}
    lanes = [lane for lane in world.lanes if lane.block_id in blocks]
    crosswalks = [c for c in world.crosswalks if c.road_id in blocks]
    patches = [p for p in world.patches if p.block_id in blocks]
    return lanes, crosswalks, patches


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, sort_keys=True, separators=(",", ":")))


def _write_feather(path: Path, table: pa.Table) -> None:
    feather.write_feather(table, path, compression="uncompressed")


def _pose_table(timestamps_ns: np.ndarray, poses: np.ndarray) -> pa.Table:
    quats = np.array([matrix_to_quat_wxyz(p[:3, :3]) for p in poses]).reshape(-1, 4)
    columns = {"timestamp_ns": pa.array(timestamps_ns, pa.int64())}
    for i, name in enumerate(("qw", "qx", "qy", "qz")):
        columns[name] = pa.array(quats[:, i], pa.float64())
    for i, name in enumerate(("tx_m", "ty_m", "tz_m")):
        columns[name] = pa.array(poses[:, i, 3], pa.float64())
    return pa.table(columns)


def write_calibration(folder: Path, rig: Av2Rig) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    names = list(rig.sensor_names)
    extrinsics = [rig.ego_SE3_sensor(n) for n in names]
    quats = np.array([matrix_to_quat_wxyz(t[:3, :3]) for t in extrinsics])
    columns = {"sensor_name": pa.array(names, pa.string())}
    for i, name in enumerate(("qw", "qx", "qy", "qz")):
        columns[name] = pa.array(quats[:, i], pa.float64())
    for i, name in enumerate(("tx_m", "ty_m", "tz_m")):
        columns[name] = pa.array([t[i, 3] for t in extrinsics], pa.float64())
    _write_feather(folder / "egovehicle_SE3_sensor.feather", pa.table(columns))
    cameras = rig.cameras(RING_CAMERAS + STEREO_CAMERAS)
    intrinsics = {
        "sensor_name": pa.array([c.name for c in cameras], pa.string()),
        "fx_px": pa.array([c.fx for c in cameras], pa.float64()), "fy_px": pa.array([c.fy for c in cameras], pa.float64()),
        "cx_px": pa.array([c.cx for c in cameras], pa.float64()), "cy_px": pa.array([c.cy for c in cameras], pa.float64()),
        "k1": pa.array([0.0] * len(cameras), pa.float64()), "k2": pa.array([0.0] * len(cameras), pa.float64()),
        "k3": pa.array([0.0] * len(cameras), pa.float64()),
        "height_px": pa.array([c.height for c in cameras], pa.uint16()),
        "width_px": pa.array([c.width for c in cameras], pa.uint16()),
    }
    _write_feather(folder / "intrinsics.feather", pa.table(intrinsics))


def write_map_folder(folder: Path, log_id: str, city: str, city_map_id: int, lanes: list, crosswalks: list,
                     patches: list) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"log_map_archive_{log_id}____{city}_city_{city_map_id}.json"
    _write_json(path, map_archive(lanes, crosswalks, patches))
    rings = [p.polygon for p in patches] + [lane.polygon for lane in lanes]
    stacked = np.concatenate(rings) if rings else np.zeros((1, 2))
    lo = np.floor(stacked.min(axis=0)) - 10.0
    hi = np.ceil(stacked.max(axis=0)) + 10.0
    # city -> array pixels: p_img = s * (R p_city + t), 1 m cells; the ground is flat at z = 0
    _write_json(folder / f"{log_id}___img_Sim2_city.json", {"R": [1.0, 0.0, 0.0, 1.0], "t": [-float(lo[0]), -float(lo[1])], "s": 1.0})
    shape = (int(hi[1] - lo[1]), int(hi[0] - lo[0]))
    np.save(folder / f"{log_id}_ground_height_surface____{city}.npy", np.zeros(shape, dtype=np.float16))
    return path


def lidar_sweep_table(rig: Av2Rig, rng: np.random.Generator) -> pa.Table:
    """Ground returns of 8 beams x 90 azimuths of the up LiDAR, in the ego frame."""
    origin = rig.ego_SE3_sensor("up_lidar")[:3, 3]
    elevations = np.radians(np.linspace(-24.0, -2.5, 8))
    azimuths = np.radians(np.arange(0.0, 360.0, 4.0))
    ranges = (origin[2] + EGO_HEIGHT_M) / np.tan(-elevations)
    r, a = np.meshgrid(ranges, azimuths, indexing="ij")
    r = r * (1.0 + 0.003 * rng.standard_normal(r.shape))
    x, y = origin[0] + r * np.cos(a), origin[1] + r * np.sin(a)
    z = -EGO_HEIGHT_M + 0.01 * rng.standard_normal(r.shape)
    beams = np.repeat(np.arange(8, dtype=np.uint8) * 4, len(azimuths)).reshape(r.shape)
    offsets = np.broadcast_to((a / (2 * np.pi) * SWEEP_PERIOD_NS).astype(np.int32), r.shape)
    return pa.table({
        "x": pa.array(x.ravel().astype(np.float16)), "y": pa.array(y.ravel().astype(np.float16)),
        "z": pa.array(z.ravel().astype(np.float16)),
        "intensity": pa.array(rng.integers(5, 40, r.size).astype(np.uint8)),
        "laser_number": pa.array(beams.ravel()), "offset_ns": pa.array(offsets.ravel()),
    })


def write_av2_log(root: Path, world: World, drive: Drive, spec: Av2LogSpec, *, rig: Av2Rig = Av2Rig(),
                  style: RenderStyle | None = None, render_config: RenderConfig = RenderConfig(),
                  paint: PaintMap | None = None, overwrite: bool = False) -> Path:
    """Write one log; returns its folder `<root>/sensor/<split>/<log_id>`."""
    if drive.duration_s + 1e-9 < spec.duration_s:
        raise ValueError(f"log {spec.log_id}: {spec.n_sweeps} sweeps need a {spec.duration_s:.2f} s drive, "
                         f"got {drive.duration_s:.2f} s")
    target = Path(root) / "sensor" / spec.split / spec.log_id
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists (pass overwrite=True to replace it)")
    with atomic_folder(target) as staging:
        _write_log(staging, world, drive, spec, rig, style or RenderStyle.from_seed(hash_seed(spec.log_id)),
                   render_config, paint or paint_map_from_world(world))
    return target


def hash_seed(text: str) -> int:
    """A stable 32-bit seed from a string (Python's hash() is salted per process)."""
    import hashlib

    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little")


def _write_log(folder: Path, world: World, drive: Drive, spec: Av2LogSpec, rig: Av2Rig, style: RenderStyle,
               render_config: RenderConfig, paint: PaintMap) -> None:
    t0 = spec.start_timestamp_ns
    sweeps = sweep_timestamps_ns(spec)
    cameras = {name: camera_timestamps_ns(sweeps, name) for name in RING_CAMERAS}
    stamps = np.unique(np.concatenate([sweeps, *cameras.values()]))
    poses = drive.poses_at((stamps - t0) / 1e9)
    poses[:, 2, 3] = EGO_HEIGHT_M
    _write_feather(folder / "city_SE3_egovehicle.feather", _pose_table(stamps, poses))
    write_calibration(folder / "calibration", rig)
    trajectory = poses[:, :2, 3]
    lanes, crosswalks, patches = crop_world(world, trajectory[:: max(1, len(trajectory) // 200)], spec.map_margin_m)
    write_map_folder(folder / "map", spec.log_id, spec.city, spec.city_map_id, lanes, crosswalks, patches)

    pose_at = dict(zip(stamps.tolist(), poses))
    renderer = SceneRenderer(paint, rig.cameras(RING_CAMERAS), style, render_config, ground_z_m=-EGO_HEIGHT_M)
    for name in RING_CAMERAS:
        (folder / "sensors" / "cameras" / name).mkdir(parents=True, exist_ok=True)
    for k in range(len(sweeps)):
        for index, name in enumerate(RING_CAMERAS):
            ns = int(cameras[name][k])
            image = renderer.render(name, pose_at[ns], noise_seed=k * len(RING_CAMERAS) + index)
            (folder / "sensors" / "cameras" / name / f"{ns}.jpg").write_bytes(encode_jpeg(image, spec.jpeg_quality))
    lidar_dir = folder / "sensors" / "lidar"
    lidar_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([hash_seed(spec.log_id), 0x11DA])
    for sweep_ns in sweeps.tolist():
        _write_feather(lidar_dir / f"{sweep_ns}.feather", lidar_sweep_table(rig, rng))



