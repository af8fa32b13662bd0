"""Poses between coordinate reference systems: WGS84 fixes and map frames → a store's CRS.

Headings need care: a projected CRS's grid north differs from true north by the meridian
convergence (≈0.4° in UTM 32N at Karlsruhe), so a heading is carried across by
projecting a second point a few metres along it (geodesically, on WGS84) and measuring
the direction of the projected segment. That works for any CRS pyproj knows.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from pyproj import CRS, Geod

from uvilar.geometry import rigid
from uvilar.proj import transform_xy, transformer

_GEOD = Geod(ellps="WGS84")
_PROBE_M = 10.0  # length of the segment that carries a heading across; small vs. curvature


def lonlat_heading_to_crs(
    lon_deg: NDArray[np.float64], lat_deg: NDArray[np.float64], yaw_enu_rad: NDArray[np.float64], crs: str
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """WGS84 positions with ENU headings (0 = east, CCW) → (x_m, y_m, yaw_rad) in ``crs``.

    All arrays [N]. The yaw is the direction, in ``crs``, of the geodesic leaving the
    point along the heading.
    """
    lon = np.atleast_1d(np.asarray(lon_deg, dtype=np.float64))
    lat = np.atleast_1d(np.asarray(lat_deg, dtype=np.float64))
    yaw = np.atleast_1d(np.asarray(yaw_enu_rad, dtype=np.float64))
    t = transformer("EPSG:4326", crs)
    x, y = transform_xy(t, lon, lat)
    azimuth_deg = 90.0 - np.rad2deg(yaw)  # geodesic azimuth: clockwise from north
    lon2, lat2, _ = _GEOD.fwd(list(lon), list(lat), list(azimuth_deg), [_PROBE_M] * len(lon))
    x2, y2 = transform_xy(t, np.asarray(lon2, dtype=np.float64), np.asarray(lat2, dtype=np.float64))
    return x, y, np.arctan2(y2 - y, x2 - x)


def reproject_se3(vehicle_to_world: NDArray[np.float64], src: str, dst: str) -> NDArray[np.float64]:
    """A 4×4 pose in CRS ``src`` → the same pose in CRS ``dst`` (position and heading)."""
    if CRS.from_user_input(src) == CRS.from_user_input(dst):
        return np.array(vehicle_to_world, dtype=np.float64)
    t = transformer(src, dst)
    pose = np.asarray(vehicle_to_world, dtype=np.float64)
    x, y, z = pose[:3, 3]
    fwd = pose[:2, 0] / max(float(np.hypot(*pose[:2, 0])), 1e-12)
    x1, y1 = t.transform(x, y)
    x2, y2 = t.transform(x + _PROBE_M * fwd[0], y + _PROBE_M * fwd[1])
    delta = np.arctan2(y2 - y1, x2 - x1) - np.arctan2(fwd[1], fwd[0])
    c, s = np.cos(delta), np.sin(delta)
    return rigid(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ pose[:3, :3], (x1, y1, z))
