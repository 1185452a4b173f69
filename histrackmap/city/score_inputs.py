"""What the city score needs of each element, computed once per element and kept between scores.

A city score (`histrackmap.city.metrics`) matches the whole city at once, but almost all of its
work is per element: a GT element's mask on G-mAP's grid, its K FPS points, its polylines cut to
the driven area (GAP); a prediction's crossing mask; and, for both, where it lies and how many
scenes drove there (the drive buckets). `ScoreInputs` keeps these per element, keyed by the
element's content (id, class and exact geometry bytes), and the drive counts per element with the
scenes they count: scoring the city again after a fold step recomputes only the elements the step
changed or added, adds the new scene's area to the others' counts, and re-cuts only the GT elements
the new scene's area meets. The results do not depend on what was kept: every cached value is the
value a cold score computes (tested: a score with a warm cache equals a cold one, bit for bit).

GAP's cut: each GT polyline is cut to the union of the driven areas that meet its box (in fold
order), which inside the box is the union of all the areas: the same cut as against the city's
whole driven area, computed where the element is (so an added scene re-cuts only what it meets).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.city.gt import GtElement, element_lines
from histrackmap.city.state import CityElement, FoldedScene
from histrackmap.city.tiles import SparseMask, fps_points, geometry_mask
from histrackmap.metrics.config import MetricsConfig
from histrackmap.metrics.gap import clip_gt
from histrackmap.types import MapClass

FloatArray = NDArray[np.float64]
SAMPLES = 20


def samples_of(geometries: list[shapely.Geometry], crossing: bool) -> list[FloatArray]:
    """Where an element is, for its drive count: a crossing's representative point; a line's 20
    points at the middles of 20 equal stretches of its length (GT and predictions alike)."""
    if crossing:
        return [shapely.get_coordinates(shapely.point_on_surface(g)) for g in geometries]
    fractions = (np.arange(SAMPLES) + 0.5) / SAMPLES
    return [shapely.get_coordinates(shapely.line_interpolate_point(g, fractions, normalized=True)) for g in geometries]


@dataclass(eq=False)
class GtEntry:
    """One GT element's score inputs (its drive counts and GAP cut filled in by `ScoreInputs`)."""

    mask: SparseMask | None  # crossings: the filled mask (lines need only their FPS points)
    box: FloatArray  # (4,) box of the crossing mask's pixel centres (all inf: no pixel, or a line)
    points: FloatArray  # G-mAP's K FPS points (lines); (0, 2) for crossings
    lines: list[FloatArray]  # polylines (a crossing's rings) for GAP
    samples: FloatArray  # (S, 2)
    counts: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cut_key: tuple[str, ...] | None = None  # the scenes (`scene_key`) whose areas `cut` was made with
    cut: list[FloatArray] = field(default_factory=list)


@dataclass(eq=False)
class PredEntry:
    """One fused element's score inputs."""

    geometry: shapely.Geometry
    coords: FloatArray  # its polyline (a crossing's closed ring)
    mask: SparseMask | None  # crossings: the filled mask
    samples: FloatArray
    counts: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass(eq=False)
class GmnEntry:
    """One line of GlobalMapNet's GT map: its pieces inside the driven area and each piece's (upper)
    median drive count, with the scenes (`scene_key`) they were made with."""

    line: FloatArray
    cut_key: tuple[str, ...] | None = None
    cut: list[FloatArray] = field(default_factory=list)
    medians: list[int] = field(default_factory=list)


@dataclass(eq=False)
class _Counted:
    samples: FloatArray
    counts: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def _gt_key(element: GtElement) -> tuple:
    return element.gt_id, element.class_id, shapely.to_wkb(element.geometry)


def _gmn_key(class_id: int, line: FloatArray) -> tuple:
    line = np.ascontiguousarray(line, dtype=np.float64)
    return int(class_id), line.tobytes(), line.shape


def _pred_key(element: CityElement) -> tuple:
    return element.element_id, element.class_id, element.xy.tobytes(), element.xy.shape


def scene_key(scene_id: str, area: shapely.Geometry) -> str:
    """A folded scene as the kept inputs know it: its id and its driven area's exact bytes."""
    return f"{scene_id}:{hashlib.sha256(shapely.to_wkb(area)).hexdigest()[:32]}"


def _gt_entry(element: GtElement, config: MetricsConfig) -> GtEntry:
    crossing = element.class_id == MapClass.PED_CROSSING
    mask = geometry_mask(element.geometry, config.gmap_cell_m, filled=crossing)
    if crossing:
        return GtEntry(mask, mask.box(), np.zeros((0, 2)), element_lines(element),
                       samples_of([element.geometry], True)[0])
    return GtEntry(None, np.full(4, np.inf), fps_points(mask, config.gmap_num_points), element_lines(element),
                   samples_of([element.geometry], False)[0])


def _pred_entry(element: CityElement, config: MetricsConfig) -> PredEntry:
    geometry = element.geometry()
    mask = geometry_mask(geometry, config.gmap_cell_m, filled=True) if element.is_crossing else None
    coords = shapely.get_coordinates(geometry.exterior if element.is_crossing else geometry)
    return PredEntry(geometry, coords, mask, samples_of([geometry], element.is_crossing)[0])


def _add_counts(areas: list[shapely.Geometry], entries: Sequence[GtEntry | PredEntry | _Counted], *, fresh: bool) -> None:
    """Each entry's counts plus how many of `areas` contain each of its samples (`fresh`: set, not added)."""
    if not entries:
        return
    samples = np.concatenate([e.samples for e in entries])
    counts = np.zeros(len(samples), dtype=np.int64)
    for area in areas:
        if area.is_empty:
            continue
        x0, y0, x1, y1 = area.bounds
        inside = np.flatnonzero((samples[:, 0] >= x0) & (samples[:, 0] <= x1) & (samples[:, 1] >= y0)
                                & (samples[:, 1] <= y1))
        if len(inside):
            shapely.prepare(area)
            counts[inside] += shapely.intersects_xy(area, samples[inside, 0], samples[inside, 1])
    offsets = np.cumsum([0] + [len(e.samples) for e in entries])
    for k, entry in enumerate(entries):
        part = counts[offsets[k]:offsets[k + 1]]
        entry.counts = part if fresh else entry.counts + part


class ScoreInputs:
    """The per-element score inputs of one city (one metrics config), kept between scores.

    `update(scenes, gt_elements, city_elements)` brings every entry up to date and returns them in
    the elements' order; entries of elements that are gone are dropped. Counters say what the last
    update computed (`last`: new GT / prediction entries, GT cuts, and whether the counts were
    reset because the scenes are not the ones counted before plus new ones)."""

    def __init__(self, config: MetricsConfig):
        self.config = config
        self._gt: dict[tuple, GtEntry] = {}
        self._pred: dict[tuple, PredEntry] = {}
        self._gmn: dict[tuple, GmnEntry] = {}
        self._scenes: tuple[str, ...] = ()  # the scenes (`scene_key`) counted so far, fold order
        self.last: dict[str, int] = {}

    def entries(self, gt_elements: tuple[GtElement, ...], city_elements: tuple[CityElement, ...]
                ) -> tuple[list[GtEntry], list[PredEntry]]:
        """The entries of these elements, in their order (after `update` with them)."""
        return [self._gt[_gt_key(e)] for e in gt_elements], [self._pred[_pred_key(e)] for e in city_elements]

    def gmn_entries(self, lines: list[tuple[int, FloatArray]]) -> list[GmnEntry]:
        """The entries of GlobalMapNet's GT lines (class id, polyline), in their order (after `update`)."""
        return [self._gmn[_gmn_key(c, line)] for c, line in lines]

    def update(self, scenes: tuple[FoldedScene, ...], gt_elements: tuple[GtElement, ...],
               city_elements: tuple[CityElement, ...], gmn_lines: list[tuple[int, FloatArray]] | None = None,
               ) -> tuple[list[GtEntry], list[PredEntry]]:
        signature = tuple(scene_key(s.scene_id, s.area) for s in scenes)
        appended = signature[:len(self._scenes)] == self._scenes
        areas = [s.area for s in scenes]
        gt_keys = [_gt_key(e) for e in gt_elements]
        pred_keys = [_pred_key(e) for e in city_elements]
        made_gt = {k: _gt_entry(e, self.config) for k, e in zip(gt_keys, gt_elements) if k not in self._gt}
        made_pred = {k: _pred_entry(e, self.config) for k, e in zip(pred_keys, city_elements) if k not in self._pred}
        gt = {k: self._gt[k] if k in self._gt else made_gt[k] for k in gt_keys}
        pred = {k: self._pred[k] if k in self._pred else made_pred[k] for k in pred_keys}
        made: list[GtEntry | PredEntry | _Counted] = [*made_gt.values(), *made_pred.values()]
        n_gt = len(made_gt)
        kept: list[GtEntry | PredEntry | _Counted] = [e for k, e in gt.items() if k in self._gt]
        kept += [e for k, e in pred.items() if k in self._pred]
        _add_counts(areas, made, fresh=True)  # the new entries: every area
        if not appended:  # other scenes than those counted: the kept entries counted again
            _add_counts(areas, kept, fresh=True)
        elif len(self._scenes) < len(areas):  # the kept entries: plus the scenes new to them
            _add_counts(areas[len(self._scenes):], kept, fresh=False)
        n_cut = self._cut(areas, signature, gt)
        gmn = {_gmn_key(c, line): self._gmn.get(_gmn_key(c, line)) or GmnEntry(np.asarray(line, dtype=np.float64))
               for c, line in gmn_lines or []}
        n_cut += self._cut_gmn(areas, signature, gmn)
        self._gt, self._pred, self._gmn, self._scenes = gt, pred, gmn, signature
        self.last = {"gt_new": n_gt, "pred_new": len(made) - n_gt, "gt_cut": n_cut, "recounted": int(not appended)}
        return [gt[k] for k in gt_keys], [pred[k] for k in pred_keys]

    @staticmethod
    def _cut_gmn(areas: list[shapely.Geometry], signature: tuple[str, ...], gmn: dict[tuple, GmnEntry]) -> int:
        """GlobalMapNet's GT lines cut as the GT's (`_cut`), and each piece's median drive count (the
        areas that meet the line's box are all that can contain a piece's point)."""
        tree = shapely.STRtree(np.array(areas, dtype=object)) if areas and gmn else None
        n_cut = 0
        for entry in gmn.values():
            line = entry.line
            meeting = [] if tree is None or not len(line) else \
                sorted(int(k) for k in tree.query(shapely.box(*line.min(axis=0), *line.max(axis=0))))
            key = tuple(signature[k] for k in meeting)
            if entry.cut_key == key:
                continue
            union = shapely.union_all(np.array([areas[k] for k in meeting], dtype=object)) if meeting \
                else shapely.Polygon()
            entry.cut = clip_gt([line], union)
            pieces = [_Counted(s) for s in samples_of([shapely.LineString(p) for p in entry.cut], False)]
            _add_counts([areas[k] for k in meeting], pieces, fresh=True)
            entry.medians = [int(np.sort(p.counts)[len(p.counts) // 2]) for p in pieces]
            entry.cut_key = key
            n_cut += 1
        return n_cut

    def _cut(self, areas: list[shapely.Geometry], signature: tuple[str, ...], gt: dict[tuple, GtEntry]) -> int:
        """Each GT entry's polylines cut to the union of the areas meeting their box (GAP); returns
        how many were cut again (their geometry or the areas meeting them changed)."""
        if not gt:
            return 0
        tree = shapely.STRtree(np.array(areas, dtype=object)) if areas else None
        n_cut = 0
        for entry in gt.values():
            meeting: list[int] = []
            if entry.lines and tree is not None:
                box = np.concatenate([np.min([line.min(axis=0) for line in entry.lines], axis=0),
                                      np.max([line.max(axis=0) for line in entry.lines], axis=0)])
                meeting = sorted(int(k) for k in tree.query(shapely.box(*box)))
            key = tuple(signature[k] for k in meeting)
            if entry.cut_key == key:
                continue
            union = shapely.union_all(np.array([areas[k] for k in meeting], dtype=object)) if meeting \
                else shapely.Polygon()
            entry.cut = clip_gt(entry.lines, union)
            entry.cut_key = key
            n_cut += 1
        return n_cut
