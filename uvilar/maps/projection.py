"""Metric projections for map sources that come in WGS84 (OSM, KITTI OXTS).

By default a local transverse Mercator centred on the data (scale error < 1e-5 within
~30 km of the centre); or any projected, metre-based CRS the user names with ``--crs``.
:func:`lonlat_to_crs` places one WGS84 point in any CRS pyproj knows (a store's).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyproj
from numpy.typing import ArrayLike, NDArray

from uvilar.errors import UvilarError
from uvilar.proj import transform_xy, transformer

ROUND_TRIP_TOLERANCE_M = 0.01


def local_tmerc(lon0_deg: float, lat0_deg: float) -> str:
    """PROJ string of a transverse Mercator centred at (lon0, lat0), WGS84, metres."""
    return f"+proj=tmerc +lat_0={lat0_deg:.7f} +lon_0={lon0_deg:.7f} +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"


@dataclass(frozen=True)
class Projector:
    """WGS84 lon/lat (degrees) ↔ a metric CRS (x east, y north, metres)."""

    crs: str
    _fwd: pyproj.Transformer = field(init=False, repr=False, compare=False)
    _inv: pyproj.Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            crs = pyproj.CRS.from_user_input(self.crs)
        except pyproj.exceptions.CRSError as e:
            raise UvilarError(
                f"--crs {self.crs!r} is not a CRS pyproj understands ({e}); use e.g. EPSG:32632 or a PROJ string"
            ) from None
        if crs.is_geocentric:
            raise UvilarError(
                f"--crs {self.crs!r} is geocentric (Earth-centred X, Y, Z in metres), not a map "
                "projection; choose a projected metric CRS such as the local UTM zone, or leave "
                "--crs out"
            )
        if crs.is_geographic:
            raise UvilarError(
                f"--crs {self.crs!r} is geographic (in degrees), not a projected CRS; "
                "choose a metric one such as the local UTM zone, or leave --crs out"
            )
        if not crs.is_projected:
            raise UvilarError(
                f"--crs {self.crs!r} is not a projected CRS (it is {crs.type_name}); "
                "choose a metric one such as the local UTM zone, or leave --crs out"
            )
        units = {a.unit_name for a in crs.axis_info}
        if not units <= {"metre", "meter"}:
            raise UvilarError(f"--crs {self.crs!r} has axis units {sorted(units)}; it must be in metres")
        object.__setattr__(self, "_fwd", transformer("EPSG:4326", self.crs))
        object.__setattr__(self, "_inv", transformer(self.crs, "EPSG:4326"))

    @classmethod
    def for_bounds(cls, west: float, south: float, east: float, north: float) -> Projector:
        return cls(local_tmerc((west + east) / 2.0, (south + north) / 2.0))

    def forward(self, lon: ArrayLike, lat: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return transform_xy(self._fwd, lon, lat)

    def inverse(self, x: ArrayLike, y: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return transform_xy(self._inv, x, y)

    def _local_frame(self, west: float, south: float, east: float, north: float) -> tuple[float, float]:
        """(scale, rotation in degrees of the CRS's east axis) at the worst corner of the box."""
        worst_scale, worst_rot = 1.0, 0.0
        d = 1e-4
        for lon, lat in ((west, south), (east, south), (west, north), (east, north)):
            x, y = self.forward([lon, lon + d, lon], [lat, lat, lat + d])
            metres_east = d * 111_320.0 * np.cos(np.radians(lat))
            metres_north = d * 110_574.0
            ex, ey = (x[1] - x[0]) / metres_east, (y[1] - y[0]) / metres_east
            nx, ny = (x[2] - x[0]) / metres_north, (y[2] - y[0]) / metres_north
            scale = float(np.sqrt(abs(ex * ny - ey * nx))) * (1.0 if ex * ny - ey * nx > 0 else -1.0)
            rot = float(np.degrees(np.arctan2(ey, ex)))
            if abs(scale - 1.0) > abs(worst_scale - 1.0):
                worst_scale = scale
            if abs(rot) > abs(worst_rot):
                worst_rot = rot
        return worst_scale, worst_rot

    def check_fits(self, west: float, south: float, east: float, north: float) -> float:
        """Raise unless the CRS maps this lon/lat box with < 1 cm round trip; returns the max error (m)."""
        lon = np.linspace(west, east, 9)
        lat = np.linspace(south, north, 9)
        lon_g, lat_g = np.meshgrid(lon, lat)
        x, y = self.forward(lon_g.ravel(), lat_g.ravel())
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise UvilarError(
                f"CRS {self.crs!r} cannot represent the data extent "
                f"({west:.4f},{south:.4f},{east:.4f},{north:.4f}); choose a CRS that covers it"
            )
        lon2, lat2 = self.inverse(x, y)
        x2, y2 = self.forward(lon2, lat2)
        err = float(np.max(np.hypot(x2 - x, y2 - y)))
        # the CRS must be east-north and near-conformal-metric over the box: a far-away
        # UTM zone is finite but mirrored, rotated or stretched there
        scale, convergence_deg = self._local_frame(west, south, east, north)
        if err > ROUND_TRIP_TOLERANCE_M or not (0.99 < scale < 1.01) or abs(convergence_deg) > 5.0:
            raise UvilarError(
                f"CRS {self.crs!r} does not fit the data extent ({west:.4f},{south:.4f},{east:.4f},"
                f"{north:.4f}): round-trip error {err:.3g} m, scale {scale:.3f}, grid rotation "
                f"{convergence_deg:.1f}°; use the local UTM zone or leave --crs out for an "
                "automatic local transverse Mercator"
            )
        return err


def lonlat_to_crs(lon_deg: float, lat_deg: float, crs: str) -> tuple[float, float]:
    """A WGS84 point (degrees) → (x, y) in ``crs``; NaN or inf where ``crs`` cannot place it
    (outside a projection's domain)."""
    try:
        t = transformer("EPSG:4326", crs)
    except UvilarError as e:
        raise UvilarError(
            f"CRS {crs!r} is not one pyproj understands ({e.__cause__}); give the position in the "
            "CRS's own metres instead (--center X,Y)"
        ) from None
    x, y = transform_xy(t, lon_deg, lat_deg)
    return float(x), float(y)
