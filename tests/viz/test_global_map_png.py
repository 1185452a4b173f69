"""The global-map PNG: written atomically, decoded with cv2, colours where the geometry is."""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa
import pytest
import shapely

import data_specs.frames
from data_specs.common import poses_to_arrow
from histrackmap.geometry.se3 import se2_matrix
from histrackmap.merge.geoparquet import with_geo_metadata
from histrackmap.viz.global_map_png import FOOTER_PX, HEADER_PX, MIN_WIDTH_PX, RenderStyle, render_global_map


def _frames(ego_xy: list[tuple[float, float]]) -> pa.Table:
    poses = np.stack([se2_matrix(0.0, x, y) for x, y in ego_xy])
    n = len(ego_xy)
    return data_specs.frames.validate(pa.table({
        "dataset": ["av2"] * n, "scene_id": ["log-1"] * n, "frame_index": pa.array(np.arange(n), pa.int32()),
        "timestamp_ns": pa.array(np.arange(n, dtype=np.int64)), "sample_token": [""] * n, "location": ["PIT"] * n,
        "local2global": poses_to_arrow(poses), "ego2global": poses_to_arrow(poses),
        "cameras": pa.array([[] for _ in range(n)], pa.list_(data_specs.frames.CAMERA_TYPE)),
    }))


def _map(geometries: list[shapely.Geometry], classes: list[int]) -> pa.Table:
    n = len(geometries)
    table = pa.table({
        "dataset": ["av2"] * n, "scene_id": ["log-1"] * n, "instance_id": pa.array(range(n), pa.int64()),
        "class_id": pa.array(classes, pa.int8()), "score": pa.array([0.9] * n, pa.float32()),
        "n_frames": pa.array([1] * n, pa.int32()), "first_frame": pa.array([0] * n, pa.int32()),
        "last_frame": pa.array([0] * n, pa.int32()),
        "geometry": pa.array(list(shapely.to_wkb(np.array(geometries, dtype=object))), pa.binary()),
    })
    return with_geo_metadata(table, "av2 city frame (PIT)")


SCENE = _map([shapely.LineString([(0, 0), (100, 0)]),  # divider
              shapely.LineString([(0, 20), (100, 20)]),  # boundary
              shapely.Polygon([(40, 5), (60, 5), (60, 15), (40, 15)])],  # crossing
             [1, 2, 0])
EGO = _frames([(0.0, -10.0), (50.0, -10.0), (100.0, -10.0)])


def _pixel(image: np.ndarray, canvas, x: float, y: float) -> np.ndarray:
    u, v = np.round(canvas.to_pixels(np.array([[x, y]]))[0]).astype(int)
    return image[v, u].astype(int)  # BGR


def test_png_layout_follows_the_documented_numbers(tmp_path):
    # bounds x 0..100, y -10..20; margin 10 m at 5 px/m: 600 x 250 px of map.
    canvas = render_global_map(SCENE, EGO, tmp_path / "map.png", title="log-1",
                               style=RenderStyle(pixels_per_m=5.0, margin_m=10.0))
    assert (canvas.x0_m, canvas.y1_m, canvas.pixels_per_m) == (-10.0, 30.0, 5.0)
    assert canvas.width_px == 600 and canvas.height_px == HEADER_PX + 250 + FOOTER_PX
    image = cv2.imread(str(tmp_path / "map.png"), cv2.IMREAD_COLOR)
    assert image.shape == (canvas.height_px, canvas.width_px, 3)
    np.testing.assert_array_equal(canvas.to_pixels(np.array([[50.0, 0.0]])), [[300.0, HEADER_PX + 150.0]])


def test_each_class_is_drawn_in_its_colour_where_it_lies(tmp_path):
    canvas = render_global_map(SCENE, EGO, tmp_path / "map.png", title="log-1",
                               style=RenderStyle(pixels_per_m=5.0, margin_m=10.0))
    image = cv2.imread(str(tmp_path / "map.png"), cv2.IMREAD_COLOR)
    b, g, r = _pixel(image, canvas, 25.0, 0.0)  # divider
    assert r > 180 and g < 80 and b < 80
    b, g, r = _pixel(image, canvas, 25.0, 20.0)  # boundary
    assert g > 130 and r < 80 and b < 80
    b, g, r = _pixel(image, canvas, 50.0, 10.0)  # inside the crossing: translucent blue over white
    assert b > r + 60 and 150 < r < 230
    b, g, r = _pixel(image, canvas, 40.0, 10.0)  # its outline
    assert b > 180 and r < 80
    b, g, r = _pixel(image, canvas, 25.0, -10.0)  # ego path, grey
    assert abs(b - r) < 10 and r < 200
    np.testing.assert_array_equal(_pixel(image, canvas, 25.0, 10.0), [255, 255, 255])  # empty map: white
    assert (image[:HEADER_PX] < 100).any()  # the title's dark text
    assert (image[-FOOTER_PX:] < 100).any()  # scale bar and its label


def test_dark_background_and_a_narrow_scene_centred(tmp_path):
    lone = _map([shapely.LineString([(0, 0), (10, 0)])], [1])
    canvas = render_global_map(lone, _frames([(5.0, -2.0)]), tmp_path / "dark.png", title="narrow",
                               style=RenderStyle(background="dark", pixels_per_m=10.0, margin_m=2.0))
    image = cv2.imread(str(tmp_path / "dark.png"), cv2.IMREAD_COLOR)
    assert canvas.width_px == MIN_WIDTH_PX  # 14 m x 10 px/m = 140 px, padded to the minimum width
    assert canvas.to_pixels(np.array([[5.0, 0.0]]))[0, 0] == pytest.approx(MIN_WIDTH_PX / 2)  # centred
    np.testing.assert_array_equal(image[HEADER_PX + 3, 3], [28, 28, 28])
    b, g, r = _pixel(image, canvas, 2.0, 0.0)
    assert r > 200 and g < 120


def test_big_scene_is_scaled_down_to_the_size_limit(tmp_path):
    wide = _map([shapely.LineString([(0, 0), (3000, 0)])], [2])
    canvas = render_global_map(wide, _frames([(0.0, 0.0)]), tmp_path / "wide.png", title="wide",
                               style=RenderStyle(pixels_per_m=4.0, margin_m=0.0, max_side_px=1500))
    assert canvas.pixels_per_m == pytest.approx(0.5) and canvas.width_px == 1500


def test_an_empty_map_still_renders_and_writes_atomically(tmp_path):
    from data_specs import global_map

    path = tmp_path / "sub" / "empty.png"
    render_global_map(with_geo_metadata(global_map.empty(), "f"), EGO, path, title="empty")
    assert cv2.imread(str(path)) is not None
    assert [p.name for p in path.parent.iterdir()] == ["empty.png"]  # no temporary file left
    with pytest.raises(ValueError, match="background"):
        RenderStyle(background="pink")


def _overlay(gt: list, statuses: dict[int, str]):  # noqa: ANN202
    """A GmapOverlay from hand-made tables: gt rows (track, class, geometry, matched instance or None)."""
    import data_specs.global_gt
    import data_specs.gmap_matches
    from histrackmap.viz.overlay import GmapOverlay

    global_gt = data_specs.global_gt.validate(pa.table({
        "dataset": ["av2"] * len(gt), "scene_id": ["log-1"] * len(gt), "gt_track_id": [g[0] for g in gt],
        "class_id": pa.array([g[1] for g in gt], pa.int8()), "n_frames": [1] * len(gt), "first_frame": [0] * len(gt),
        "last_frame": [0] * len(gt), "area_px": [10] * len(gt), "threshold": [0.75] * len(gt),
        "matched_instance_id": pa.array([g[3] for g in gt], pa.int64()),
        "geometry": [shapely.to_wkb(g[2]) for g in gt]}))
    ids = sorted(statuses)
    matches = data_specs.gmap_matches.validate(pa.table({
        "dataset": ["av2"] * len(ids), "scene_id": ["log-1"] * len(ids), "instance_id": ids,
        "class_id": pa.array([1] * len(ids), pa.int8()), "score": pa.array([0.9] * len(ids), pa.float32()),
        "threshold": [0.75] * len(ids), "status": [statuses[i] for i in ids],
        "matched_gt_track_ids": pa.array([[] for _ in ids], pa.list_(pa.int64())),
        "nearest_gt_m": pa.array([None] * len(ids), pa.float64()), "best_iou": pa.array([None] * len(ids), pa.float64())}))
    return GmapOverlay.from_tables(global_gt, matches)


def test_overlay_draws_gt_beneath_and_marks_false_positives_and_missed_gt(tmp_path):
    from histrackmap.viz.overlay import LEGEND_PX

    scene = _map([shapely.LineString([(0, 0), (100, 0)]), shapely.LineString([(0, 10), (100, 10)])], [1, 1])
    gt = [(0, 1, shapely.MultiLineString([[(0, 0), (100, 0)]]), 0),  # under the matched divider
          (1, 1, shapely.MultiLineString([[(0, 20), (100, 20)]]), None)]  # missed
    overlay = _overlay(gt, {0: "matched", 1: "false_positive"})
    style = RenderStyle(pixels_per_m=5.0, margin_m=10.0)
    canvas = render_global_map(scene, EGO, tmp_path / "map.png", title="log-1", style=style, overlay=overlay)
    plain = render_global_map(scene, EGO, tmp_path / "plain.png", title="log-1", style=style)
    assert (plain.y1_m, canvas.y1_m) == (20.0, 30.0)  # the view takes in the GT (y = 20) too
    assert canvas.height_px == plain.height_px + 10 * 5 + LEGEND_PX  # 10 m more map, one more footer row
    image = cv2.imread(str(tmp_path / "map.png"), cv2.IMREAD_COLOR)
    b, g, r = _pixel(image, canvas, 30.0, 0.0)  # the matched divider: solid red over its GT
    assert r > 180 and g < 80
    b, g, r = _pixel(image, canvas, 30.0, 20.0)  # the missed GT alone: a faint red band
    assert 200 < r and 150 < g < 235 and abs(int(g) - int(b)) < 10
    b, g, r = _pixel(image, canvas, 30.0, 0.4)  # 2 px off the divider: beside its 2 px line, in the 6 px GT band
    assert r > 200 and 150 < g < 235
    np.testing.assert_array_equal(_pixel(image, canvas, 30.0, 1.0), [255, 255, 255])  # 5 px off: outside
    (u0, v0), (u1, _) = np.round(canvas.to_pixels(np.array([[0.0, 10.0], [100.0, 10.0]]))).astype(int)
    row = image[v0, u0 + 20:u1 - 20].astype(int)  # along the false positive: dashes, so red and white alternate
    red = (row[:, 2] > 180) & (row[:, 1] < 100)
    assert 0.3 < red.mean() < 0.7
    middle = (u0 + u1) // 2
    assert (image[v0 - 5:v0 + 6, middle - 5:middle + 6] < 60).all(axis=2).sum() > 10  # the dark cross at its middle
    ring = canvas.to_pixels(np.array([[50.0, 20.0]]))[0] + [7, 0]  # the ring's right edge, 7 px from its centre
    b, g, r = image[int(round(ring[1])), int(round(ring[0]))].astype(int)
    assert r > 180 and g < 120
    assert (image[:HEADER_PX, canvas.width_px // 2:] < 100).any()  # the threshold, right of the title
