"""A GeoPackage (OGC 12-128r18, version 1.3) written with sqlite3 alone, for QGIS users.

No GDAL in the environment (no pyogrio / fiona / geopandas), and the format is small: the
application id and version pragmas, `gpkg_spatial_ref_sys` with its three required rows (plus
the layer's own frame), `gpkg_contents`, `gpkg_geometry_columns`, one feature table per layer
whose `geom` holds GeoPackageBinary (a "GP" header: version 0, flags = little-endian with an
[minx, maxx, miny, maxy] envelope, the srs id, the envelope, then standard little-endian WKB).
A local metric frame gets its own engineering SRS row (id `LOCAL_SRS_ID`); WGS84 layers use 4326.
Written to a temporary file beside the target and renamed into place.
"""

from __future__ import annotations

import os
import sqlite3
import struct
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

FIXED_LAST_CHANGE = "1970-01-01T00:00:00.000Z"  # gpkg_contents.last_change: artifacts hold no wall-clock time

APPLICATION_ID = 0x47504B47  # "GPKG"
USER_VERSION = 10300
LOCAL_SRS_ID = 990001
WGS84_SRS_ID = 4326
_WGS84_WKT = ('GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],PRIMEM["Greenwich",0],'
              'UNIT["degree",0.0174532925199433],AUTHORITY["EPSG","4326"]]')
_SQL_TYPES = {int: "INTEGER", float: "REAL", str: "TEXT"}


@dataclass(frozen=True)
class Layer:
    """One feature table: name, geometries, and attribute columns (ints, floats or strings)."""

    name: str
    geometries: Sequence[shapely.Geometry]
    columns: Mapping[str, Sequence[object]]
    srs_id: int = LOCAL_SRS_ID
    description: str = ""


def geometry_blob(geometry: shapely.Geometry, srs_id: int) -> bytes:
    """GeoPackageBinary of one geometry."""
    if geometry.is_empty:
        return b"GP" + bytes([0, 0b00010001]) + struct.pack("<i", srs_id) + shapely.to_wkb(geometry, byte_order=1)
    x0, y0, x1, y1 = shapely.bounds(geometry)
    header = b"GP" + bytes([0, 0b00000011]) + struct.pack("<i", srs_id) + struct.pack("<4d", x0, x1, y0, y1)
    return header + shapely.to_wkb(geometry, byte_order=1, output_dimension=2)


def parse_blob(blob: bytes) -> tuple[int, shapely.Geometry]:
    """(srs id, geometry) of a GeoPackageBinary (what a reader does; used by the tests)."""
    if blob[:2] != b"GP" or blob[2] != 0:
        raise ValueError("not a GeoPackageBinary blob")
    flags = blob[3]
    envelope = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}[(flags >> 1) & 0b111]
    (srs_id,) = struct.unpack("<i" if flags & 1 else ">i", blob[4:8])
    return srs_id, shapely.from_wkb(blob[8 + envelope:])


def _sql_type(values: Sequence[object]) -> str:
    kinds = {_SQL_TYPES.get(type(v.item()) if hasattr(v, "item") else type(v), "TEXT") for v in values}
    return kinds.pop() if len(kinds) == 1 else "TEXT"


def write_geopackage(path: str | os.PathLike, layers: Sequence[Layer], *, local_frame: str) -> Path:
    """Write the layers into a new GeoPackage at `path` (replaced atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with sqlite3.connect(tmp) as db:
            db.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            db.execute(f"PRAGMA user_version = {USER_VERSION}")
            db.execute("CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER PRIMARY KEY, "
                       "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, "
                       "definition TEXT NOT NULL, description TEXT)")
            db.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)", [
                ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", "undefined cartesian coordinate reference system"),
                ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"),
                ("WGS 84 geodetic", WGS84_SRS_ID, "EPSG", 4326, _WGS84_WKT, "longitude/latitude coordinates in decimal degrees"),
                (local_frame, LOCAL_SRS_ID, "histrackmap", LOCAL_SRS_ID,
                 'ENGCRS["' + local_frame.replace('"', "'") + '",EDATUM["local"],CS[Cartesian,2],'
                 'AXIS["x",east,LENGTHUNIT["metre",1]],AXIS["y",north,LENGTHUNIT["metre",1]]]',
                 "the dataset's local metric frame (no geographic reference)"),
            ])
            db.execute("CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, "
                       "identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME NOT NULL DEFAULT "
                       "(strftime('%Y-%m-%dT%H:%M:%fZ','now')), min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, "
                       "srs_id INTEGER, CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id))")
            db.execute("CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
                       "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL, "
                       "CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name))")
            for layer in layers:
                _write_layer(db, layer)
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _write_layer(db: sqlite3.Connection, layer: Layer) -> None:
    names = list(layer.columns)
    columns = ", ".join(f'"{n}" {_sql_type(layer.columns[n])}' for n in names)
    db.execute(f'CREATE TABLE "{layer.name}" (fid INTEGER PRIMARY KEY AUTOINCREMENT, geom BLOB'
               + (f", {columns}" if columns else "") + ")")
    types = {g.geom_type.upper() for g in layer.geometries}
    geometry_type = types.pop() if len(types) == 1 else "GEOMETRY"
    db.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)", (layer.name, geometry_type, layer.srs_id))
    bounds = shapely.bounds(np.array(layer.geometries, dtype=object)) if len(layer.geometries) else np.zeros((0, 4))
    bounds = bounds[np.isfinite(bounds).all(axis=1)]
    extent = (bounds[:, 0].min(), bounds[:, 1].min(), bounds[:, 2].max(), bounds[:, 3].max()) if len(bounds) else (None,) * 4
    # last_change is fixed: an artifact holds no wall-clock time (its default, 'now', made every run's
    # GeoPackage bytes, hence the city artifact's digest and the report's key, differ)
    db.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, description, last_change, min_x, min_y, "
               "max_x, max_y, srs_id) VALUES (?, 'features', ?, ?, ?, ?, ?, ?, ?, ?)",
               (layer.name, layer.name, layer.description, FIXED_LAST_CHANGE,
                *[None if v is None else float(v) for v in extent], layer.srs_id))
    placeholders = ", ".join("?" for _ in range(len(names) + 1))
    rows = []
    for k, geometry in enumerate(layer.geometries):
        values = [layer.columns[n][k] for n in names]
        values = [v.item() if hasattr(v, "item") else v for v in values]
        rows.append((geometry_blob(geometry, layer.srs_id), *values))
    column_list = ", ".join(["geom"] + [f'"{n}"' for n in names])
    db.executemany(f'INSERT INTO "{layer.name}" ({column_list}) VALUES ({placeholders})', rows)
