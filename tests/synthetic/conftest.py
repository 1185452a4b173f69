"""Small synthetic datasets shared by the synthetic tests, and independent checks against the world.

The checks recompute what the ground truth must be from the generator's own records (world
dividers, drivable-area rings, crosswalk outlines) with plain shapely, and what a camera must see
(paint on divider points, asphalt on lane centres, sky above the horizon) with plain numpy
projection, so they share no code with the extractors or the renderer.
"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import shapely
from shapely import ops
from shapely.geometry import LinearRing, LineString, MultiLineString, Polygon, box

from histrackmap.synthetic.config import DriveConfig, WorldConfig
from histrackmap.synthetic.world import generate_world

TINY_SWEEPS = 32
TINY_KEYFRAMES = 8


# --- fixtures ----------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def tiny_world():
    """3x2 grid: two T junctions, four bends, three roads; medians and lane drops likely."""
    return generate_world(WorldConfig(seed=7, grid_shape=(3, 2), n_roundabouts=0, block_size_m=(120.0, 140.0),
                                      p_median=0.5, p_lane_drop=0.6, p_crosswalk=1.0))


@pytest.fixture(scope="session")
def av2_tiny(tmp_path_factory, tiny_world):
    """One AV2 val log of TINY_SWEEPS sweeps through the tiny world, starting before a junction."""
    from histrackmap.synthetic.av2_writer import Av2LogSpec, write_av2_log
    from histrackmap.synthetic.route import plan_drive

    root = tmp_path_factory.mktemp("av2_tiny")
    spec = Av2LogSpec(log_id="5f2b7c1e-0000-4000-8000-00000000a001", split="val", n_sweeps=TINY_SWEEPS)
    drive = plan_drive(tiny_world, DriveConfig(duration_s=spec.duration_s, p_start_stopped=0.0, p_stop_at_junction=0.0),
                       np.random.default_rng(11), start_lane_id=_lane_before_junction(tiny_world))
    write_av2_log(root, tiny_world, drive, spec)
    return SimpleNamespace(root=root, world=tiny_world, spec=spec, drive=drive,
                           log_dir=root / "sensor" / "val" / spec.log_id)


def _lane_before_junction(world) -> int:  # noqa: ANN001
    """A road lane that ends at a junction, so a short drive crosses a crosswalk."""
    return next(lane.id for lane in world.lanes if not lane.is_intersection and lane.left_neighbor_id is not None
                and lane.successors and all(world.lane_by_id[s].is_intersection for s in lane.successors))


@pytest.fixture(scope="session")
def nuscenes_tiny(tmp_path_factory, tiny_world):
    """A v1.0-trainval dataroot with one train and one val scene in the tiny world."""
    from histrackmap.synthetic.nuscenes_writer import CameraRig, NuScenesDatasetSpec, write_nuscenes_dataroot
    from histrackmap.synthetic.paint import paint_map_from_world
    from histrackmap.synthetic.render import RenderStyle
    from histrackmap.synthetic.route import plan_drive
    from histrackmap.synthetic.world_to_nuscenes import image_source, map_geometry, scene_spec

    root = tmp_path_factory.mktemp("nuscenes_tiny") / "nuscenes"
    scenes, styles = [], {}
    for index, name in enumerate(("scene-0061", "scene-0103")):  # official train / val names
        drive = plan_drive(tiny_world, DriveConfig(duration_s=(TINY_KEYFRAMES - 1) * 0.5 + 0.05, p_start_stopped=0.0),
                           np.random.default_rng(20 + index), start_lane_id=_lane_before_junction(tiny_world) if index else None)
        scenes.append(scene_spec(name, drive, 1_533_150_000_000_000 + index * 10**9, TINY_KEYFRAMES))
        styles[name] = RenderStyle.from_seed(index)
    rig = CameraRig.nuscenes_default(480, 270)
    spec = NuScenesDatasetSpec(location="boston-seaport", map_geometry=map_geometry(tiny_world), scenes=tuple(scenes),
                               rig=rig, version="v1.0-trainval")
    write_nuscenes_dataroot(root, spec, image_source=image_source(paint_map_from_world(tiny_world), rig, styles))
    return SimpleNamespace(root=root, world=tiny_world, rig=rig, spec=spec)


@pytest.fixture(scope="session")
def checks():
    return SimpleNamespace(gt_errors=gt_errors, projection=projection, lidar_local2global=lidar_local2global,
                           painted=painted, lane_centres=lane_centres)


# --- independent ground truth -----------------------------------------------------------------
def _local(global_SE3_local: np.ndarray, points: np.ndarray) -> np.ndarray:
    inverse = np.linalg.inv(global_SE3_local)
    return np.asarray(points)[:, :2] @ inverse[:2, :2].T + inverse[:2, 3]


def _rings(area) -> list[np.ndarray]:  # noqa: ANN001
    polygons = [area] if area.geom_type == "Polygon" else list(area.geoms)
    return [np.asarray(r.coords) for p in polygons for r in (p.exterior, *p.interiors)]


def _dense(geometry, step: float = 0.5) -> np.ndarray:  # noqa: ANN001
    lines = [g for g in shapely.get_parts(geometry) if g.geom_type == "LineString" and g.length > 1e-6]
    if not lines:
        return np.zeros((0, 2))
    return np.concatenate([np.array([ln.interpolate(t).coords[0] for t in np.arange(0.0, ln.length + 1e-9, step)])
                           for ln in lines])


def crossing_contour(ring_local: np.ndarray, roi_box) -> Polygon | None:  # noqa: ANN001
    """The outline of a crossing inside the ROI as docs/data.md defines it (ring cut, merged, closed)."""
    ring = LinearRing(ring_local)
    if not ring.is_ccw:
        ring = LinearRing(np.asarray(ring.coords)[::-1])
    cut = ring.intersection(roi_box)
    if cut.is_empty:
        return None
    if cut.geom_type != "LineString":
        cut = ops.linemerge([g for g in shapely.get_parts(cut) if g.geom_type == "LineString"])
    coords = np.concatenate([np.asarray(g.coords) for g in shapely.get_parts(cut)])
    if len(coords) < 3:
        return None
    polygon = Polygon(coords).buffer(0)
    return polygon if polygon.area >= 1.0 else None


def gt_errors(world, frames: list[dict], gt: list[dict], local2global: np.ndarray, half_x: float = 30.0,  # noqa: ANN001
              half_y: float = 15.0) -> dict[str, float]:
    """Worst distances between extracted and world geometry over all frames, and crossing counts.

    div_vertex / div_clip: extracted divider vertices off the ROI edge / on it, to the nearest world
    divider; div_cover: world divider points (ROI shrunk 1 m) to the nearest extracted divider;
    bnd_vertex / bnd_cover: the same for boundaries against the drivable area's rings.
    """
    out = dict(div_vertex=0.0, div_clip=0.0, div_cover=0.0, bnd_vertex=0.0, bnd_cover=0.0,
               crossings=0, crossings_found=0, frames_with_dividers=0)
    roi = box(-half_x, -half_y, half_x, half_y)
    inner = box(-half_x + 1, -half_y + 1, half_x - 1, half_y - 1)
    rings = _rings(world.drivable_area)
    for f in range(len(frames)):
        pose = local2global[f]
        truth_div = MultiLineString([_local(pose, d.points) for d in world.dividers])
        truth_bnd = MultiLineString([_local(pose, r) for r in rings])
        mine = [g for g in gt if g["frame_index"] == f]
        ext = {c: [np.asarray(g["points"]) for g in mine if g["class_id"] == c] for c in (0, 1, 2)}
        for points in ext[1]:
            on_edge = (np.abs(np.abs(points[:, 0]) - half_x) < 1e-6) | (np.abs(np.abs(points[:, 1]) - half_y) < 1e-6)
            distance = shapely.distance(shapely.points(points), truth_div)
            out["div_vertex"] = max(out["div_vertex"], float(distance[~on_edge].max(initial=0.0)))
            out["div_clip"] = max(out["div_clip"], float(distance[on_edge].max(initial=0.0)))
        for points in ext[2]:
            out["bnd_vertex"] = max(out["bnd_vertex"], float(shapely.distance(shapely.points(points), truth_bnd).max()))
        # docs/data.md drops dividers lying on a boundary (lane drops end on the curb): so does the truth
        boundary_pieces = [g for g in shapely.get_parts(truth_bnd.intersection(roi)) if g.length > 0]
        kept = [g for g in shapely.get_parts(truth_div.intersection(roi)) if g.length > 0
                and not any(g.buffer(0.3).intersection(b.buffer(0.3)).area > 0.2 * min(g.length, b.length)
                            for b in boundary_pieces)]
        truth_div_kept = MultiLineString(kept) if kept else MultiLineString()
        for truth, extracted, key in ((truth_div_kept, ext[1], "div_cover"), (truth_bnd, ext[2], "bnd_cover")):
            dense = _dense(truth.intersection(inner))
            if len(dense):
                if key == "div_cover":
                    out["frames_with_dividers"] += 1
                distance = (shapely.distance(shapely.points(dense), MultiLineString(extracted)) if extracted
                            else np.full(len(dense), np.inf))
                out[key] = max(out[key], float(distance.max()))
        for crosswalk in world.crosswalks:
            contour = crossing_contour(_local(pose, crosswalk.polygon), roi)
            if contour is None:
                continue
            out["crossings"] += 1
            if any(Polygon(e).buffer(0).intersection(contour).area >= 0.9 * contour.area for e in ext[0]):
                out["crossings_found"] += 1
    return out


def lidar_local2global(ego2global: np.ndarray, ego_SE3_lidar: np.ndarray) -> np.ndarray:
    """nuScenes local frame as docs/data.md builds it: LiDAR x, y and the LiDAR's yaw turned to x-forward."""
    out = []
    for pose in ego2global:
        lidar = pose @ ego_SE3_lidar
        yaw = np.arctan2(lidar[1, 0], lidar[0, 0]) + np.pi / 2
        matrix = np.eye(4)
        matrix[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        matrix[:2, 3] = lidar[:2, 3]
        out.append(matrix)
    return np.stack(out)


# --- projection check -------------------------------------------------------------------------
def painted(world, points_global: np.ndarray, margin_m: float = 0.3) -> np.ndarray:  # noqa: ANN001
    """The points on a painted stretch of a world divider (away from dash ends), as (N, 6) rows of
    x, y, the unit ground normal of the divider there, and the distances back and ahead along it to
    the ends of the painted stretch (dash ends)."""
    lines = [LineString(d.points) for d in world.dividers]
    points = shapely.points(points_global)
    nearest = shapely.STRtree(lines).nearest(points)
    rows = []
    for index in np.unique(nearest):
        mine = np.flatnonzero(nearest == index)
        line, intervals = lines[index], world.dividers[index].paint_intervals_s
        if not len(intervals):
            continue
        u = shapely.line_locate_point(line, points[mine])
        inside = np.any((intervals[None, :, 0] + margin_m <= u[:, None]) & (u[:, None] <= intervals[None, :, 1] - margin_m), axis=1)
        keep = inside & (shapely.distance(points[mine], line) < 0.05)
        ahead = shapely.get_coordinates(shapely.line_interpolate_point(line, np.minimum(u + 0.1, line.length)))
        behind = shapely.get_coordinates(shapely.line_interpolate_point(line, np.maximum(u - 0.1, 0.0)))
        tangent = (ahead - behind) / np.maximum(np.linalg.norm(ahead - behind, axis=1, keepdims=True), 1e-9)
        start = np.max(np.where(intervals[None, :, 0] <= u[:, None], intervals[None, :, 0], -np.inf), axis=1)
        end = np.min(np.where(intervals[None, :, 1] >= u[:, None], intervals[None, :, 1], np.inf), axis=1)
        rows.append(np.c_[points_global[mine], -tangent[:, 1], tangent[:, 0], u - start, end - u][keep])
    return np.concatenate(rows) if rows else np.zeros((0, 6))


_CENTRES: dict[int, np.ndarray] = {}


def lane_centres(world, spacing: float = 1.0) -> np.ndarray:  # noqa: ANN001
    """Points on road lane centre lines, at least 1.5 m from crosswalks and stop lines."""
    if id(world) in _CENTRES:
        return _CENTRES[id(world)]
    keep_out = shapely.union_all([Polygon(c.polygon).buffer(1.5) for c in world.crosswalks]
                                 + [LineString(s.points).buffer(1.5) for s in world.stop_lines])
    points = []
    for lane in world.lanes:
        if lane.is_intersection:
            continue
        line = LineString(lane.centerline)
        points += [line.interpolate(t).coords[0] for t in np.arange(0.5, line.length, spacing)]
    points = np.array(points)
    _CENTRES[id(world)] = points[~shapely.contains_xy(keep_out, points[:, 0], points[:, 1])]
    return _CENTRES[id(world)]


def projection(image_rgb: np.ndarray, K: np.ndarray, global_SE3_cam: np.ndarray, painted_points: np.ndarray,
               centre_points: np.ndarray, max_distance_m: float = 30.0) -> dict[str, float]:
    """Project painted GT divider points (`painted`: x, y, ground normal) and lane centres
    (`lane_centres`) into one image and classify the pixels there; count sky pixels above the horizon.

    A divider point is visible when it is in front, inside the image, within `max_distance_m`,
    its 15 cm stroke spans at least one pixel across and the ends of its dash are two pixels away
    (finer detail is below what a camera resolves). Paint: brighter than the asphalt by 35 grey levels, or yellow (R - B > 45). A visible
    point hits when paint lies within max(1.5 px, 8 cm on the ground) of its pixel.
    """
    cam_SE3_global = np.linalg.inv(global_SE3_cam)
    height, width = image_rgb.shape[:2]

    def project(points_xy: np.ndarray, full: bool = False, keep: np.ndarray | None = None):  # noqa: ANN202
        xyz = np.c_[points_xy, np.zeros(len(points_xy))] @ cam_SE3_global[:3, :3].T + cam_SE3_global[:3, 3]
        depth = xyz[:, 2]
        uv = (xyz @ K.T)[:, :2] / np.maximum(depth, 1e-6)[:, None]
        ground = np.linalg.norm(points_xy - global_SE3_cam[:2, 3], axis=1)
        visible = ((depth > 0.5) & (uv[:, 0] >= 2) & (uv[:, 0] < width - 3) & (uv[:, 1] >= 2) & (uv[:, 1] < height - 3)
                   & (ground < max_distance_m))
        if full:
            return uv, depth, visible
        if keep is not None:
            visible &= keep
        return np.round(uv[visible]).astype(int), depth[visible]

    image = image_rgb.astype(np.float64)
    gray = image.mean(axis=2)
    centres, _ = project(centre_points)
    asphalt = float(np.median(gray[centres[:, 1], centres[:, 0]])) if len(centres) else float(np.median(gray))
    paint = (gray > asphalt + 35) | ((image[..., 0] - image[..., 2] > 45) & (gray > asphalt))
    to_paint = cv2.distanceTransform((~paint).astype(np.uint8), cv2.DIST_L2, 3)
    if len(painted_points) and painted_points.shape[1] == 6:
        xy, normal, back, ahead = painted_points[:, :2], painted_points[:, 2:4], painted_points[:, 4], painted_points[:, 5]
        tangent = np.stack([normal[:, 1], -normal[:, 0]], axis=1)
        centre, _, _ = project(xy, full=True)
        side_a, _, _ = project(xy + 0.075 * normal, full=True)
        side_b, _, _ = project(xy - 0.075 * normal, full=True)
        # the stroke spans a pixel across (perpendicular to the line's image), and the dash ends
        # are two pixels away in the image
        ahead_px, _, _ = project(xy + 0.05 * tangent, full=True)
        along = (ahead_px - centre) / np.maximum(np.linalg.norm(ahead_px - centre, axis=1, keepdims=True), 1e-9)
        across = side_a - side_b
        width_px = np.abs(across[:, 0] * along[:, 1] - across[:, 1] * along[:, 0])
        ends = [project(xy + sign * np.minimum(d, 50.0)[:, None] * tangent, full=True)[0] for sign, d in ((-1, back), (1, ahead))]
        resolved = ((width_px >= 1.0)
                    & (np.linalg.norm(ends[0] - centre, axis=1) >= 2.0) & (np.linalg.norm(ends[1] - centre, axis=1) >= 2.0))
        uv, depth = project(xy, keep=resolved)
    elif len(painted_points):
        uv, depth = project(painted_points[:, :2])
    else:
        uv, depth = np.zeros((0, 2), int), np.zeros(0)
    radius = np.maximum(1.5, 0.08 * K[0, 0] / np.maximum(depth, 1e-6))
    hits = to_paint[uv[:, 1], uv[:, 0]] <= radius
    c = image[centres[:, 1], centres[:, 0]] if len(centres) else np.zeros((0, 3))
    neutral = (np.abs(c[:, 0] - c[:, 1]) < 14) & (np.abs(c[:, 1] - c[:, 2]) < 14)
    on_asphalt = neutral & (np.abs(c.mean(axis=1) - asphalt) < 22) & ~paint[centres[:, 1], centres[:, 0]] if len(c) else np.zeros(0, bool)
    # sky: rays more than 2 degrees above the horizon
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], axis=-1)
    rays = rays @ global_SE3_cam[:3, :3].T
    up = rays[..., 2] / np.linalg.norm(rays, axis=-1) > np.sin(np.radians(2.0))
    sky = (image[..., 2] >= image[..., 0] - 4) & (gray > 100)
    return dict(divider_points=int(len(uv)), divider_hits=int(hits.sum()), centre_points=int(len(centres)),
                centre_asphalt=int(on_asphalt.sum()), sky_pixels=int(up.sum()), sky_ok=int((sky & up).sum()))
