"""Junction geometry: T / 4-way intersections and roundabouts.

An intersection is a polygon through its arms' end cross-sections with curb corners rounded by
quadratic Bezier curves, plus one connector lane per allowed movement (straight lanes pair by
index, left turns use the inner lanes, right turns the outer ones). A roundabout is a one-lane
counter-clockwise ring around a grass island, with entry and exit connectors at every arm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import Point, Polygon

from histrackmap.geometry import exact
from histrackmap.synthetic.elements import DrivablePatch, FloatArray, LaneSegment, MarkType
from histrackmap.synthetic.layout import RoadSpec
from histrackmap.synthetic.paths import arc_path, bezier_points, offset_polyline
from histrackmap.synthetic.roads import OVERLAP_M, ArmEnd, IdCounter, LaneEnd

CORNER_ROOM_M = 5.0
MIN_RADIUS_M = 10.0
RING_WIDTH_M = 5.5


@dataclass(frozen=True)
class ArmProfile:
    """What sizing a junction needs from a road end: direction and curb half widths."""

    outward: FloatArray
    half_left_m: float
    half_right_m: float


def arm_profile(spec: RoadSpec, end: str) -> ArmProfile:
    points = spec.waypoints
    direction = points[1] - points[0] if end == "a" else points[-2] - points[-1]
    outward = direction / exact.norm(direction)
    if end == "a":
        return ArmProfile(outward, spec.lanes.half_width_m("bwd", "a"), spec.lanes.half_width_m("fwd", "a"))
    return ArmProfile(outward, spec.lanes.half_width_m("fwd", "b"), spec.lanes.half_width_m("bwd", "b"))


def _angle(v: FloatArray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _left(v: FloatArray) -> FloatArray:
    return np.array([-v[1], v[0]])


def _corner_point(u_i: FloatArray, half_left_i: float, u_j: FloatArray, half_right_j: float):  # noqa: ANN202
    """Where arm i's left curb line meets arm j's right curb line: (t_i, t_j, point) or None."""
    matrix = np.stack([u_i, -u_j], axis=1)
    if abs(exact.det_2x2(matrix)) < 0.17:  # within ~10 degrees of parallel
        return None
    rhs = -half_right_j * _left(u_j) - half_left_i * _left(u_i)
    t_i, t_j = exact.solve_2x2(matrix, rhs)
    return t_i, t_j, t_i * u_i + half_left_i * _left(u_i)


def _ccw_order(profiles: list[ArmProfile]) -> list[int]:
    return sorted(range(len(profiles)), key=lambda i: _angle(profiles[i].outward))


def junction_radius(profiles: list[ArmProfile], roundabout: bool) -> float:
    """Distance from the junction centre to where its roads begin."""
    order = _ccw_order(profiles)
    radius = max(MIN_RADIUS_M, max(max(p.half_left_m, p.half_right_m) for p in profiles) + 3.0)
    for a, b in zip(order, order[1:] + order[:1]):
        gap = (_angle(profiles[b].outward) - _angle(profiles[a].outward)) % (2 * np.pi)
        if gap >= np.radians(170):
            continue
        hit = _corner_point(profiles[a].outward, profiles[a].half_left_m, profiles[b].outward, profiles[b].half_right_m)
        if hit is not None:
            radius = max(radius, hit[0] + CORNER_ROOM_M, hit[1] + CORNER_ROOM_M)
    if roundabout:
        radius = max(radius + 4.0, ring_radii(profiles)[2] + 12.0)
    return float(radius)


def ring_radii(profiles: list[ArmProfile]) -> tuple[float, float, float]:
    """(island, ring centre line, outer curb) radii of a roundabout."""
    widest = max(max(p.half_left_m, p.half_right_m) for p in profiles)
    island = float(np.clip(widest + 1.0, 8.0, 12.0))
    return island, island + RING_WIDTH_M / 2.0, island + RING_WIDTH_M


@dataclass(eq=False)
class JunctionGeometry:
    lanes: list[LaneSegment] = field(default_factory=list)
    patches: list[DrivablePatch] = field(default_factory=list)
    links: list[tuple[int, int]] = field(default_factory=list)  # (predecessor, successor) to add to road lanes


def _connector(lane_id: int, block: int, start: LaneEnd, h0: FloatArray, end: LaneEnd, h3: FloatArray,
               start_width: float | None = None, end_width: float | None = None) -> LaneSegment:
    points, tangents = bezier_points(start.point, h0, end.point, h3)
    t = np.linspace(0.0, 1.0, len(points))
    width = (1 - t) * (start.width_m if start_width is None else start_width) + t * (end.width_m if end_width is None else end_width)
    return LaneSegment(
        id=lane_id, left_boundary=offset_polyline(points, tangents, width / 2.0),
        right_boundary=offset_polyline(points, tangents, -width / 2.0), centerline=points,
        left_mark=MarkType.NONE, right_mark=MarkType.NONE, left_neighbor_id=None, right_neighbor_id=None,
        predecessors=(start.lane_id,), successors=(end.lane_id,), is_intersection=True, block_id=block)


def _exterior_ring(geometry) -> FloatArray:  # noqa: ANN001
    polygon = shapely.geometry.polygon.orient(Polygon(geometry.exterior), 1.0)
    return np.asarray(polygon.exterior.coords)[:-1, :2]


def _patches_from(area, block: int, ids: IdCounter) -> list[DrivablePatch]:  # noqa: ANN001
    parts = [area] if area.geom_type == "Polygon" else list(area.geoms)
    return [DrivablePatch(ids(), _exterior_ring(p), True, block) for p in parts if p.area > 1.0]


def build_intersection(node: int, center: FloatArray, arms: list[ArmEnd], ids: IdCounter, block: int) -> JunctionGeometry:
    geo = JunctionGeometry()
    order = sorted(range(len(arms)), key=lambda i: _angle(arms[i].outward))
    ring: list[FloatArray] = []
    for a, b in zip(order, order[1:] + order[:1]):
        arm, nxt = arms[a], arms[b]
        ring += [arm.right_corner, arm.right_corner + OVERLAP_M * arm.outward,
                 arm.left_corner + OVERLAP_M * arm.outward, arm.left_corner]
        gap = (_angle(nxt.outward) - _angle(arm.outward)) % (2 * np.pi)
        radius = float(exact.dot(arm.left_corner - center, arm.outward))
        hit = None
        if gap < np.radians(170):
            half_left = float(exact.dot(arm.left_corner - center, _left(arm.outward)))
            half_right = -float(exact.dot(nxt.right_corner - center, _left(nxt.outward)))
            hit = _corner_point(arm.outward, half_left, nxt.outward, half_right)
        if hit is not None and hit[0] < radius and hit[1] < radius:
            control = center + hit[2]
            t = np.linspace(0.0, 1.0, 14)[1:-1, None]
            ring += list((1 - t) ** 2 * arm.left_corner + 2 * (1 - t) * t * control + t ** 2 * nxt.right_corner)
    area = Polygon(np.array(ring))
    for i, arm_in in enumerate(arms):
        if not arm_in.incoming:
            continue
        heading_in = -arm_in.outward
        targets: dict[str, ArmEnd] = {}
        pairs: list[tuple[LaneEnd, LaneEnd, ArmEnd]] = []
        for j, arm_out in enumerate(arms):
            if i == j or not arm_out.outgoing:
                continue
            turn = np.degrees(np.angle(np.exp(1j * (_angle(arm_out.outward) - _angle(heading_in)))))
            if abs(turn) < 45:
                targets["straight"] = arm_out
                pairs += [(a, b, arm_out) for a, b in zip(arm_in.incoming, arm_out.outgoing)]
            elif 45 <= turn <= 150:
                targets["left"] = arm_out
                pairs.append((arm_in.incoming[0], arm_out.outgoing[0], arm_out))
            elif -150 <= turn <= -45:
                targets["right"] = arm_out
                pairs.append((arm_in.incoming[-1], arm_out.outgoing[-1], arm_out))
        # every incoming lane gets somewhere: straight on if possible, else the turn on its side
        served = {start.lane_id for start, _, _ in pairs}
        n_in = len(arm_in.incoming)
        for k, start in enumerate(arm_in.incoming):
            if start.lane_id in served:
                continue
            side = "left" if k < n_in / 2 else "right"
            for kind in ("straight", side, "right" if side == "left" else "left"):
                if kind in targets:
                    out = targets[kind].outgoing
                    index = min(k, len(out) - 1) if kind != "right" else max(len(out) - (n_in - k), 0)
                    pairs.append((start, out[index], targets[kind]))
                    break
        for start, end, arm_out in pairs:
            lane = _connector(ids(), block, start, heading_in, end, arm_out.outward)
            geo.lanes.append(lane)
            geo.links += [(start.lane_id, lane.id), (lane.id, end.lane_id)]
    lane_area = shapely.union_all([Polygon(lane.polygon).buffer(0) for lane in geo.lanes] + [area])
    filled = Polygon(lane_area.exterior) if lane_area.geom_type == "Polygon" else lane_area
    geo.patches = _patches_from(filled, block, ids)
    return geo


def build_roundabout(node: int, center: FloatArray, arms: list[ArmEnd], profiles: list[ArmProfile],
                     ids: IdCounter, block: int) -> JunctionGeometry:
    geo = JunctionGeometry()
    island, rho, outer = ring_radii(profiles)
    order = sorted(range(len(arms)), key=lambda i: _angle(arms[i].outward))
    angles = np.array([_angle(arms[i].outward) for i in order])
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
    prev_gaps = np.roll(gaps, 1)
    delta = np.minimum(np.radians(35.0), 0.4 * np.minimum(gaps, prev_gaps))
    # split points around the ring, counter-clockwise: exit then entry of each arm
    split = np.stack([angles - delta, angles + delta], axis=1).ravel()
    split = np.unwrap(split)
    split_next = np.concatenate([split[1:], split[:1] + 2 * np.pi])
    ring_ids = [ids() for _ in split]
    for k, (a0, a1) in enumerate(zip(split, split_next)):
        path = arc_path(center, rho, a0, a1 - a0)
        s = path.stations(0.0, path.length, arc_step_m=0.5)
        inner = path.offset_points(s, np.full_like(s, RING_WIDTH_M / 2.0))
        outer_b = path.offset_points(s, np.full_like(s, -RING_WIDTH_M / 2.0))
        geo.lanes.append(LaneSegment(
            id=ring_ids[k], left_boundary=inner, right_boundary=outer_b, centerline=path.evaluate(s)[0],
            left_mark=MarkType.NONE, right_mark=MarkType.NONE, left_neighbor_id=None, right_neighbor_id=None,
            predecessors=(ring_ids[k - 1],), successors=(ring_ids[(k + 1) % len(split)],),
            is_intersection=True, block_id=block))
    flares = [Point(center).buffer(outer, quad_segs=32)]
    for n, i in enumerate(order):
        arm = arms[i]
        exit_angle, entry_angle = split[2 * n], split[2 * n + 1]
        exit_ring, entry_ring = ring_ids[2 * n - 1], ring_ids[2 * n + 1]  # segments ending at / starting from
        for incoming in arm.incoming:
            point = center + rho * np.array([np.cos(entry_angle), np.sin(entry_angle)])
            tangent = np.array([-np.sin(entry_angle), np.cos(entry_angle)])
            target = LaneEnd(entry_ring, point, RING_WIDTH_M)
            lane = _connector(ids(), block, incoming, -arm.outward, target, tangent)
            geo.lanes.append(lane)
            geo.links += [(incoming.lane_id, lane.id)]
            _relink(geo, lane.id, successor_of=None, predecessor_of=entry_ring)
        for outgoing in arm.outgoing:
            point = center + rho * np.array([np.cos(exit_angle), np.sin(exit_angle)])
            tangent = np.array([-np.sin(exit_angle), np.cos(exit_angle)])
            source = LaneEnd(exit_ring, point, RING_WIDTH_M)
            lane = _connector(ids(), block, source, tangent, outgoing, arm.outward)
            geo.lanes.append(lane)
            geo.links += [(lane.id, outgoing.lane_id)]
            _relink(geo, lane.id, successor_of=exit_ring, predecessor_of=None)
        reach = outer - 1.0
        left_dir = arm.left_corner - center
        right_dir = arm.right_corner - center
        widen = np.radians(18.0)
        a_left, a_right = _angle(left_dir) + widen, _angle(right_dir) - widen
        flares.append(Polygon([arm.right_corner + OVERLAP_M * arm.outward, arm.left_corner + OVERLAP_M * arm.outward,
                               arm.left_corner, center + reach * np.array([np.cos(a_left), np.sin(a_left)]),
                               center + reach * np.array([np.cos(a_right), np.sin(a_right)]), arm.right_corner]))
    connectors = [Polygon(lane.polygon).buffer(0) for lane in geo.lanes if len(lane.predecessors) and lane.block_id == block]
    area = shapely.union_all(flares + connectors)
    area = area.buffer(4.0, quad_segs=8).buffer(-4.0, quad_segs=8)
    area = area.difference(Point(center).buffer(island, quad_segs=32))
    # AV2 drivable areas are simple polygons: cut the annulus in two through the island
    cut_angle = angles[0] + gaps[0] / 2.0
    direction = np.array([np.cos(cut_angle), np.sin(cut_angle)])
    normal = _left(direction)
    big = 4.0 * (outer + 200.0)
    half = Polygon([center + big * direction, center + big * direction + big * normal,
                    center - big * direction + big * normal, center - big * direction])
    geo.patches = _patches_from(area.intersection(half), block, ids) + _patches_from(area.difference(half), block, ids)
    return geo


def _relink(geo: JunctionGeometry, lane_id: int, successor_of: int | None, predecessor_of: int | None) -> None:
    """Record ring <-> connector links (ring lanes are rebuilt with them by the world)."""
    if successor_of is not None:
        geo.links.append((successor_of, lane_id))
    if predecessor_of is not None:
        geo.links.append((lane_id, predecessor_of))
