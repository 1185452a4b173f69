"""The city PNG: drive-count tints where the scenes drove, a metre scale bar, a legend (decoded with cv2,
pixel positions worked out by hand from the documented layout)."""

from __future__ import annotations

import cv2
import numpy as np
import shapely

from histrackmap.city.state import CityMap, FoldedScene
from histrackmap.viz.city_png import _COLOURS, DRIVE_TINTS, render_city, scale_bar_m
from histrackmap.types import MapClass


def test_tints_scale_bar_and_legend(tmp_path):
    scenes = (FoldedScene("a", 0, 1, shapely.box(0, 0, 100, 20), np.zeros((0, 2))),
              FoldedScene("b", 1, 1, shapely.box(50, 0, 150, 20), np.zeros((0, 2))))
    render_city(CityMap("av2", "PIT", "f", (), scenes, 0), None, tmp_path / "city.png", title="av2 PIT")
    image = cv2.imread(str(tmp_path / "city.png"), cv2.IMREAD_COLOR)
    # x -10..160 m, y -10..30 m (10 m margin) at 4 px/m: 680 x 160 px of map under a 40 px title band;
    # the footer: the scale bar row, then the legend rows (26 px each, all 8 legend items fit 2 rows)
    assert image.shape[1] == 680 and image.shape[0] == 40 + 160 + 26 * 3 + 8

    def at(x_m: float, y_m: float) -> tuple[int, ...]:
        return tuple(int(v) for v in image[int(40 + (30 - y_m) * 4), int((x_m + 10) * 4)])

    assert at(25, 10) == DRIVE_TINTS[0] and at(125, 10) == DRIVE_TINTS[0]  # driven once
    assert at(75, 10) == DRIVE_TINTS[1]  # driven by both: the 2-3 bucket
    assert at(25, 25) == (255, 255, 255)  # never driven
    # the scale bar: 20 m (the 1-2-5 length not above a fifth of the 170 m wide view, 34 m) = 80 px from x = 12,
    # then its label from x = 100
    assert scale_bar_m(680, 4.0) == 20.0
    bar = image[40 + 160 + 20, :, :].sum(axis=1) < 200  # dark pixels of the bar's row
    assert bar[12:93].all() and not bar[:10].any() and not bar[95:100].any() and bar[100:140].any()
    # the legend's first swatch, a divider line, centred 5 px above the first legend row's baseline
    assert tuple(int(v) for v in image[40 + 160 + 48 - 5, 22]) == _COLOURS[MapClass.DIVIDER]
