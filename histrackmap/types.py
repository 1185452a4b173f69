"""Map classes and the region of interest, shared by every stage."""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


class MapClass(enum.IntEnum):
    """Vector map element classes, MapTracker's ids."""

    PED_CROSSING = 0
    DIVIDER = 1
    BOUNDARY = 2

    @property
    def label(self) -> str:
        return self.name.lower()

    @classmethod
    def from_label(cls, label: str) -> "MapClass":
        try:
            return cls[label.upper()]
        except KeyError:
            known = ", ".join(c.label for c in cls)
            raise ValueError(f"unknown map class name {label!r} (known: {known})") from None


NUM_CLASSES = len(MapClass)
CLASS_IDS: tuple[int, ...] = tuple(int(c) for c in MapClass)

_ROI_RE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*[xX]\s*(\d+(?:\.\d+)?)\s*$")


@dataclass(frozen=True)
class Roi:
    """Rectangular region of interest centred on the local frame origin.

    `x_extent_m` runs along x (forward), `y_extent_m` along y (left): 60x30 covers x in [-30, 30],
    y in [-15, 15].
    """

    x_extent_m: float = 60.0
    y_extent_m: float = 30.0

    def __post_init__(self) -> None:
        if not (self.x_extent_m > 0 and self.y_extent_m > 0):
            raise ValueError(f"ROI extents must be positive, got {self.x_extent_m}x{self.y_extent_m}")

    @classmethod
    def parse(cls, text: str) -> "Roi":
        """Parse '60x30' (x extent by y extent, metres)."""
        match = _ROI_RE.match(text)
        if match is None:
            raise ValueError(f"ROI must look like '60x30' (x extent x y extent in metres), got {text!r}")
        return cls(float(match.group(1)), float(match.group(2)))

    @property
    def half_x_m(self) -> float:
        return self.x_extent_m / 2.0

    @property
    def half_y_m(self) -> float:
        return self.y_extent_m / 2.0

    @property
    def name(self) -> str:
        return f"{self.x_extent_m:g}x{self.y_extent_m:g}"

    def contains(self, points_xy: NDArray[np.floating]) -> NDArray[np.bool_]:
        """Boolean mask of the (..., 2) points inside the closed ROI box."""
        return (abs(points_xy[..., 0]) <= self.half_x_m) & (abs(points_xy[..., 1]) <= self.half_y_m)


ROI_60X30 = Roi(60.0, 30.0)
ROI_100X50 = Roi(100.0, 50.0)
