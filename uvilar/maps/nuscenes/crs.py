"""The nuScenes map frame and its conversion to WGS84, per map.

Every nuScenes map (and every ego pose recorded on it) uses its own metric frame: x east,
y north, metres, origin at the map's south-western corner (the semantic-prior PNGs have
pixel row = H − 10·y, column = 10·x). The devkit publishes each origin's latitude and
longitude (``NuScenesMap``'s docstring and ``nuscenes/scripts/export_poses.py``) and turns
map coordinates into lat/lon in ``export_poses.get_coordinate``: the great-circle point at
distance ``hypot(x, y)`` and bearing ``atan2(x, y)`` from the origin on a sphere of radius
6378137 m. That is exactly the inverse of the spherical azimuthal equidistant projection
centred at the origin, so the map frame *is* the PROJ CRS::

    +proj=aeqd +lat_0=<origin lat> +lon_0=<origin lon> +x_0=0 +y_0=0 +R=6378137 +units=m

which is what a nuScenes tile store records as its CRS; pyproj relates it to any other
store's CRS (e.g. the local transverse Mercator of an OSM store of the same city).

Accuracy: this reproduces the devkit's conversion to < 1 mm. How well the devkit's
origins match the world is another matter: nuScenes say that the maps are not guaranteed
to align with GPS (devkit issue #144); users report a good fit with OSM in Singapore and
offsets of tens of metres plus a scale error in boston-seaport (issues #960, #966). The
devkit docstring's mention of Web Mercator (EPSG:3857) cannot describe the frame: at
Boston's latitude Web Mercator metres are 1.35 true metres, while ego poses are metric.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uvilar.errors import UvilarError
from uvilar.proj import transform_xy, transformer

# (lat, lon) of each map's origin, as in nuscenes-devkit 1.2.0 export_poses.REFERENCE_COORDINATES
MAP_ORIGINS_LATLON_DEG: dict[str, tuple[float, float]] = {
    "boston-seaport": (42.336849169438615, -71.05785369873047),
    "singapore-onenorth": (1.2882100868743724, 103.78475189208984),
    "singapore-hollandvillage": (1.2993652317780957, 103.78217697143555),
    "singapore-queenstown": (1.2782562240223188, 103.76741409301758),
}
# [width, height] of each map in metres (the devkit's get_map_mask map_dims)
MAP_DIMS_M: dict[str, tuple[float, float]] = {
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
    "boston-seaport": (2979.5, 2118.1),
}
MAP_NAMES: tuple[str, ...] = tuple(MAP_DIMS_M)
EARTH_RADIUS_M = 6.378137e6  # export_poses.EARTH_RADIUS_METERS


def check_map_name(map_name: str) -> str:
    """Return ``map_name`` if it is one of the four nuScenes maps, else raise UvilarError."""
    if map_name not in MAP_DIMS_M:
        raise UvilarError(f"unknown nuScenes map {map_name!r}; valid maps: {', '.join(MAP_NAMES)}")
    return map_name


def map_crs(map_name: str) -> str:
    """PROJ string of a map's frame (spherical azimuthal equidistant at its origin)."""
    lat, lon = MAP_ORIGINS_LATLON_DEG[check_map_name(map_name)]
    return f"+proj=aeqd +lat_0={lat!r} +lon_0={lon!r} +x_0=0 +y_0=0 +R={EARTH_RADIUS_M:.0f} +units=m +no_defs +type=crs"


@dataclass(frozen=True)
class MapFrame:
    """One map's frame: metres x east / y north from its origin ↔ WGS84 lon/lat degrees."""

    map_name: str
    crs: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "crs", map_crs(self.map_name))

    @property
    def origin_lat_lon_deg(self) -> tuple[float, float]:
        return MAP_ORIGINS_LATLON_DEG[self.map_name]

    def to_wgs84(self, x_m: ArrayLike, y_m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Map-frame metres → (lon_deg, lat_deg)."""
        return transform_xy(transformer(self.crs, "EPSG:4326"), x_m, y_m)

    def from_wgs84(self, lon_deg: ArrayLike, lat_deg: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(lon_deg, lat_deg) → map-frame metres."""
        return transform_xy(transformer("EPSG:4326", self.crs), lon_deg, lat_deg)

    def to_crs(self, x_m: ArrayLike, y_m: ArrayLike, crs: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Map-frame metres → coordinates in another CRS (e.g. an OSM store's ``store.crs``)."""
        try:
            t = transformer(self.crs, crs)
        except UvilarError as e:
            raise UvilarError(f"CRS {crs!r} is not one pyproj understands ({e.__cause__})") from None
        return transform_xy(t, x_m, y_m)

    def lonlat_bounds(self, margin_m: float = 0.0) -> tuple[float, float, float, float]:
        """(west, south, east, north) degrees of the map's canvas plus ``margin_m``, e.g. for
        ``uvilar maps build CITY.osm.pbf --bbox W,S,E,N`` of an OSM store over the same area."""
        w, h = MAP_DIMS_M[self.map_name]
        edge_x = np.linspace(-margin_m, w + margin_m, 9)
        edge_y = np.linspace(-margin_m, h + margin_m, 9)
        xs = np.concatenate([edge_x, edge_x, np.full(9, -margin_m), np.full(9, w + margin_m)])
        ys = np.concatenate([np.full(9, -margin_m), np.full(9, h + margin_m), edge_y, edge_y])
        lon, lat = self.to_wgs84(xs, ys)
        return float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())

    def to_dict(self) -> dict[str, object]:
        lat, lon = self.origin_lat_lon_deg
        return {
            "map_name": self.map_name,
            "origin_lat_deg": lat,
            "origin_lon_deg": lon,
            "crs": self.crs,
            "axes": "x east, y north, metres from the map's south-west origin",
        }
