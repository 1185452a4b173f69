"""Seeded synthetic driving world: a road network as vector geometry in one global frame.

`generate_world(WorldConfig(seed=...))` is deterministic: the same config gives the same world,
element for element. Both dataset writers and the camera renderer derive everything from the
`World` record: lane segments (boundaries, neighbours, successors / predecessors), painted
dividers, crosswalks, stop lines and drivable surface patches; sidewalks surround the drivable
area.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from shapely.geometry import Polygon

from histrackmap.geometry.polyline import polyline_length
from histrackmap.synthetic.config import DriveConfig, WorldConfig
from histrackmap.synthetic.elements import (
    Crosswalk, DividerKind, DividerLine, DrivablePatch, LaneSegment, MarkType, StopLine,
)
from histrackmap.synthetic.junctions import (
    arm_profile, build_intersection, build_roundabout, junction_radius,
)
from histrackmap.synthetic.layout import Layout, make_layout
from histrackmap.synthetic.roads import MEDIAN_BAND_M, STUB_M, TAPER_M, IdCounter, build_road

__all__ = [
    "World", "WorldConfig", "DriveConfig", "generate_world", "LaneSegment", "DividerLine", "Crosswalk",
    "DrivablePatch", "StopLine", "MarkType", "DividerKind",
]

ID_BASE = 10_000_000


@dataclass(frozen=True, eq=False)
class World:
    config: WorldConfig
    lanes: tuple[LaneSegment, ...]
    dividers: tuple[DividerLine, ...]
    crosswalks: tuple[Crosswalk, ...]
    stop_lines: tuple[StopLine, ...]
    patches: tuple[DrivablePatch, ...]
    junction_centers: np.ndarray  # (J, 2)
    roundabout_centers: np.ndarray  # (R, 2)

    @cached_property
    def lane_by_id(self) -> dict[int, LaneSegment]:
        return {lane.id: lane for lane in self.lanes}

    @cached_property
    def drivable_area(self):  # noqa: ANN201 - shapely (Multi)Polygon
        """Union of the surface patches: its rings are the road boundaries (curbs)."""
        return shapely.union_all([Polygon(p.polygon) for p in self.patches])

    @cached_property
    def sidewalk_area(self):  # noqa: ANN201
        """A band of `sidewalk_width_m` around the drivable area (medians and islands included)."""
        width = self.config.sidewalk_width_m
        return self.drivable_area.buffer(width, quad_segs=4).difference(self.drivable_area)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.drivable_area.bounds)


def _adjust_lanes(layout: Layout, radii: dict[int, float]) -> Layout:
    """Drop medians and lane drops from roads too short to hold them."""
    roads = []
    for spec in layout.roads:
        chain = polyline_length(spec.waypoints)
        usable = chain - radii[spec.node_a] - radii[spec.node_b]
        lanes = spec.lanes
        if lanes.median_m > 0 and usable < 2 * MEDIAN_BAND_M + 40.0:
            lanes = dataclasses.replace(lanes, median_m=0.0, center_mark=MarkType.DOUBLE_SOLID_YELLOW)
        if lanes.lane_drop and usable < 2 * STUB_M + TAPER_M + 90.0:
            lanes = dataclasses.replace(lanes, lane_drop=False)
        roads.append(dataclasses.replace(spec, lanes=lanes))
    return dataclasses.replace(layout, roads=tuple(roads))


def _ensure_variety(layout: Layout, radii: dict[int, float], config: WorldConfig) -> Layout:
    """Whatever the dice said: the lane-count extremes, a lane drop and a median each appear on
    some road (the longest roads that can hold them) when the config allows them at all."""
    roads = list(layout.roads)
    usable = [polyline_length(r.waypoints) - radii[r.node_a] - radii[r.node_b]
              for r in roads]
    order = sorted(range(len(roads)), key=lambda i: (-usable[i], i))
    low, high = config.lanes_per_direction
    taken: set[int] = set()

    def pick(fits) -> int | None:  # noqa: ANN001
        return next((i for i in order if i not in taken and fits(i)), None)

    def update(i: int, **changes) -> None:  # noqa: ANN003
        roads[i] = dataclasses.replace(roads[i], lanes=dataclasses.replace(roads[i].lanes, **changes))
        taken.add(i)

    if not any(r.lanes.n_fwd == high or r.lanes.n_bwd == high for r in roads):
        update(order[0], n_fwd=high, n_bwd=high, center_mark=MarkType.DOUBLE_SOLID_YELLOW if high > 1 else roads[order[0]].lanes.center_mark)
    if not any(r.lanes.n_fwd == low and r.lanes.n_bwd == low for r in roads) and (i := pick(lambda i: True)) is not None:
        update(i, n_fwd=low, n_bwd=low, lane_drop=False)
    if config.p_lane_drop > 0 and high >= 2 and not any(r.lanes.lane_drop for r in roads):
        i = pick(lambda i: usable[i] >= 2 * STUB_M + TAPER_M + 90.0)
        if i is not None:
            update(i, n_fwd=max(2, roads[i].lanes.n_fwd), lane_drop=True)
    if config.p_median > 0 and not any(r.lanes.median_m > 0 for r in roads):
        i = pick(lambda i: usable[i] >= 2 * MEDIAN_BAND_M + 40.0)
        if i is not None:
            update(i, median_m=3.0, center_mark=MarkType.NONE)
    return dataclasses.replace(layout, roads=tuple(roads))


def _arms_of(layout: Layout) -> dict[int, list[tuple[int, str]]]:
    arms: dict[int, list[tuple[int, str]]] = {node: [] for node in layout.junctions}
    for spec in layout.roads:
        arms[spec.node_a].append((spec.id, "a"))
        arms[spec.node_b].append((spec.id, "b"))
    return arms


def _radii(layout: Layout) -> dict[int, float]:
    arms = _arms_of(layout)
    roads = {spec.id: spec for spec in layout.roads}
    return {node: junction_radius([arm_profile(roads[r], end) for r, end in arms[node]], node in layout.roundabouts)
            for node in layout.junctions}


def _relink(lanes: list[LaneSegment], links: list[tuple[int, int]]) -> list[LaneSegment]:
    successors: dict[int, set[int]] = {}
    predecessors: dict[int, set[int]] = {}
    for before, after in links:
        successors.setdefault(before, set()).add(after)
        predecessors.setdefault(after, set()).add(before)
    out = []
    for lane in lanes:
        succ = tuple(sorted(set(lane.successors) | successors.get(lane.id, set())))
        pred = tuple(sorted(set(lane.predecessors) | predecessors.get(lane.id, set())))
        out.append(dataclasses.replace(lane, successors=succ, predecessors=pred))
    return out


def generate_world(config: WorldConfig) -> World:
    """Build the world of `config` (deterministic for its seed)."""
    rng = np.random.default_rng([config.seed, 0x5EED])
    layout = make_layout(config, rng)
    layout = _adjust_lanes(layout, _radii(layout))
    layout = _ensure_variety(layout, _radii(layout), config)
    radii = _radii(layout)
    arms = _arms_of(layout)
    roads_by_id = {spec.id: spec for spec in layout.roads}
    ids = IdCounter(ID_BASE)

    crosswalk = {(spec.id, end): bool(rng.random() < config.p_crosswalk)
                 for spec in layout.roads for end in ("a", "b")}
    road_geos = {}
    for spec in layout.roads:
        road_geos[spec.id] = build_road(spec, radii[spec.node_a], radii[spec.node_b], crosswalk[(spec.id, "a")],
                                        crosswalk[(spec.id, "b")], rng, ids)
    lanes: list[LaneSegment] = [lane for geo in road_geos.values() for lane in geo.lanes]
    patches: list[DrivablePatch] = [p for geo in road_geos.values() for p in geo.patches]
    links: list[tuple[int, int]] = []
    block_base = len(layout.roads)
    for k, node in enumerate(layout.junctions):
        arm_ends = [road_geos[r].arms[end] for r, end in arms[node]]
        center = layout.node_xy[node]
        if node in layout.roundabouts:
            profiles = [arm_profile(roads_by_id[r], end) for r, end in arms[node]]
            junction = build_roundabout(node, center, arm_ends, profiles, ids, block_base + k)
        else:
            junction = build_intersection(node, center, arm_ends, ids, block_base + k)
        lanes += junction.lanes
        patches += junction.patches
        links += junction.links
    roundabouts = sorted(layout.roundabouts)
    return World(
        config=config,
        lanes=tuple(_relink(lanes, links)),
        dividers=tuple(d for geo in road_geos.values() for d in geo.dividers),
        crosswalks=tuple(c for geo in road_geos.values() for c in geo.crosswalks),
        stop_lines=tuple(s for geo in road_geos.values() for s in geo.stop_lines),
        patches=tuple(patches),
        junction_centers=layout.node_xy[list(layout.junctions)],
        roundabout_centers=layout.node_xy[roundabouts] if roundabouts else np.zeros((0, 2)),
    )
