"""The city map being built: its elements with their evidence, and the scenes folded into it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from histrackmap.types import MapClass

FloatArray = NDArray[np.float64]


class CityError(ValueError):
    """A scene cannot be folded into its city map (the message names the scene and the field)."""


@dataclass(frozen=True, eq=False)
class CityElement:
    """One fused map element. `xy` (n, 2) is a polyline, or a closed ring for a ped crossing;
    `weights` (n,) the drives averaged into each vertex. Evidence: `n_observed` scenes matched
    it (or started it), `n_unseen` scenes drove past it without seeing it; `scenes` the
    observing scenes, in fold order."""

    element_id: int
    class_id: int
    xy: FloatArray
    weights: FloatArray
    score: float
    n_observed: int
    n_unseen: int
    scenes: tuple[str, ...]

    @property
    def first_scene(self) -> str:
        return self.scenes[0]

    @property
    def last_scene(self) -> str:
        return self.scenes[-1]

    @property
    def is_crossing(self) -> bool:
        return self.class_id == MapClass.PED_CROSSING

    def geometry(self) -> shapely.Geometry:
        """The element as a shapely geometry, made once (an element never changes: `replace` makes a new one)."""
        made = self.__dict__.get("_geometry")
        if made is None:
            made = shapely.Polygon(self.xy) if self.is_crossing else shapely.LineString(self.xy)
            self.__dict__["_geometry"] = made
        return made

    def replace(self, **changes: object) -> "CityElement":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, eq=False)
class FoldedScene:
    """A scene folded into the city: its driven area and path (location frame) and when it started."""

    scene_id: str
    start_ns: int
    n_frames: int
    area: shapely.Geometry
    path: FloatArray  # (F, 2) the frames' local origins, location frame


@dataclass(frozen=True, eq=False)
class CityMap:
    dataset: str
    location: str
    frame: str  # the location's frame, as the scenes' GeoParquet `geo` metadata names it
    elements: tuple[CityElement, ...] = ()
    scenes: tuple[FoldedScene, ...] = ()
    next_id: int = 0
    n_dropped: int = 0  # elements dropped so far for being driven past unseen

    def scene_ids(self) -> tuple[str, ...]:
        return tuple(s.scene_id for s in self.scenes)
