"""GeoPackage by hand (sqlite3) and AV2 WGS84 (av2's UTM conversion, vectorised)."""

from __future__ import annotations

import sqlite3
import struct

import numpy as np
import pytest
import shapely

from histrackmap.city.gpkg import APPLICATION_ID, LOCAL_SRS_ID, USER_VERSION, Layer, geometry_blob, parse_blob, \
    write_geopackage
from histrackmap.city.wgs84 import city_to_lon_lat, geometry_to_wgs84


def test_geopackage_tables_and_blobs(tmp_path) -> None:
    line = shapely.LineString([(0.0, 0.0), (10.0, 5.0)])
    square = shapely.Polygon([(0, 0), (2, 0), (2, 2), (0, 2)])
    path = write_geopackage(tmp_path / "m.gpkg", [Layer("things", [line, square], {"k": [1, 2], "name": ["a", "b"]})],
                            local_frame="av2 city frame (PIT)")
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
        assert db.execute("PRAGMA user_version").fetchone()[0] == USER_VERSION
        srs = {r[0] for r in db.execute("SELECT srs_id FROM gpkg_spatial_ref_sys")}
        assert {-1, 0, 4326, LOCAL_SRS_ID} <= srs
        assert db.execute("SELECT data_type, min_x, max_x, max_y, srs_id FROM gpkg_contents").fetchone() == \
            ("features", 0.0, 10.0, 5.0, LOCAL_SRS_ID)
        assert db.execute("SELECT geometry_type_name FROM gpkg_geometry_columns").fetchone()[0] == "GEOMETRY"
        rows = db.execute("SELECT k, name, geom FROM things ORDER BY fid").fetchall()
    assert [(k, n) for k, n, _ in rows] == [(1, "a"), (2, "b")]
    for (_, _, blob), geometry in zip(rows, [line, square]):
        assert blob[:2] == b"GP" and blob[3] == 0b11  # little endian, [minx, maxx, miny, maxy] envelope
        assert struct.unpack("<4d", blob[8:40]) == (shapely.bounds(geometry)[0], shapely.bounds(geometry)[2],
                                                     shapely.bounds(geometry)[1], shapely.bounds(geometry)[3])
        assert parse_blob(blob) == (LOCAL_SRS_ID, geometry)
    assert parse_blob(geometry_blob(shapely.LineString(), 4326))[1].is_empty


def test_wgs84_matches_av2(tmp_path) -> None:
    from av2.geometry.utm import CityName, convert_city_coords_to_wgs84

    points = np.array([[0.0, 0.0], [1523.4, -830.2], [-5000.0, 2500.5]])
    expected_lat_lon = convert_city_coords_to_wgs84(points, CityName.PIT)
    np.testing.assert_allclose(city_to_lon_lat(points, "PIT")[:, ::-1], expected_lat_lon, atol=1e-12)
    lon, lat = city_to_lon_lat(points[:1], "PIT")[0]
    assert (lat, lon) == pytest.approx((40.44177902989321, -80.01294377242584), abs=1e-9)  # the city's origin
    moved = geometry_to_wgs84(shapely.LineString(points), "PIT")
    np.testing.assert_allclose(shapely.get_coordinates(moved), city_to_lon_lat(points, "PIT"))
    with pytest.raises(ValueError, match="AV2 location 'XYZ' has no UTM origin"):
        city_to_lon_lat(points, "XYZ")
