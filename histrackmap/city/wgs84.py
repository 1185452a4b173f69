"""AV2 city frame -> WGS84 longitude / latitude, as `av2.geometry.utm` converts (vectorised).

av2's `convert_city_coords_to_wgs84` adds the city origin's UTM coordinates
(`convert_city_coords_to_utm`) and inverts a WGS84 UTM projection of the city's zone point by point
in Python; the same projection is applied here to all points at once (tested against av2's).
"""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def av2_city(location: str):  # noqa: ANN201 - av2.geometry.utm.CityName
    from av2.geometry.utm import CityName

    try:
        return CityName(location)
    except ValueError:
        known = ", ".join(c.value for c in CityName)
        raise ValueError(f"AV2 location {location!r} has no UTM origin in av2 (known: {known})") from None


def city_to_lon_lat(points_city: FloatArray, location: str) -> FloatArray:
    """(N, 2) longitude, latitude in degrees of AV2 city-frame points (metres)."""
    from av2.geometry.utm import UTM_ZONE_MAP, convert_city_coords_to_utm
    from pyproj import Proj

    city = av2_city(location)
    points = np.asarray(points_city, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        return np.zeros((0, 2))
    utm = convert_city_coords_to_utm(points, city)
    projector = Proj(proj="utm", zone=UTM_ZONE_MAP[city], ellps="WGS84", datum="WGS84", units="m")
    lon, lat = projector(utm[:, 0], utm[:, 1], inverse=True)
    return np.stack([np.asarray(lon), np.asarray(lat)], axis=1)


def geometry_to_wgs84(geometry: shapely.Geometry, location: str) -> shapely.Geometry:
    """The geometry with every vertex converted (x = longitude, y = latitude)."""
    return shapely.transform(geometry, lambda xy: city_to_lon_lat(xy, location))
