"""The pixel grid of a tile store and of crops: the one tested pair of conversions.

Store grid
    ``origin_x_m, origin_y_m`` is the world coordinate of the *outer north-west corner*
    of pixel (row 0, col 0). Rows run north → south, columns west → east. Continuous
    pixel coordinates ``(u, v)`` = (column, row) have pixel centres at ``+0.5``::

        u = (x - origin_x_m) / resolution_m        v = (origin_y_m - y) / resolution_m

Crop grid (the frame of a pose)
    A crop of ``size_px × size_px`` around pose ``(x, y, yaw)`` is heading-up: the pose
    sits at the crop centre, the vehicle's forward axis (+x_vehicle) points to row 0 and
    its left axis (+y_vehicle) points to column 0. Pixel ``(i, j)``'s centre is at::

        x_vehicle = (size_px / 2 - (i + 0.5)) * resolution_m
        y_vehicle = (size_px / 2 - (j + 0.5)) * resolution_m

    so a crop at yaw = pi/2 (facing north) is north-up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Grid:
    """A north-up raster grid in a metric CRS. See the module docstring for conventions."""

    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        if not self.resolution_m > 0:
            raise ValueError(f"resolution_m must be > 0, got {self.resolution_m}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"grid size must be positive, got {self.width_px}×{self.height_px}")

    @classmethod
    def covering(cls, min_x_m: float, min_y_m: float, max_x_m: float, max_y_m: float, resolution_m: float) -> Grid:
        """The smallest grid aligned to multiples of ``resolution_m`` that covers the box."""
        x0 = np.floor(min_x_m / resolution_m) * resolution_m
        y1 = np.ceil(max_y_m / resolution_m) * resolution_m
        width = max(1, int(np.ceil((max_x_m - x0) / resolution_m - 1e-9)))
        height = max(1, int(np.ceil((y1 - min_y_m) / resolution_m - 1e-9)))
        return cls(float(x0), float(y1), float(resolution_m), width, height)

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """(min_x, min_y, max_x, max_y) in metres."""
        return (
            self.origin_x_m,
            self.origin_y_m - self.height_px * self.resolution_m,
            self.origin_x_m + self.width_px * self.resolution_m,
            self.origin_y_m,
        )

    def world_to_pixel(self, x_m: ArrayLike, y_m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World (x, y) metres → continuous pixel (u = column, v = row); centres at +0.5."""
        u = (np.asarray(x_m, dtype=np.float64) - self.origin_x_m) / self.resolution_m
        v = (self.origin_y_m - np.asarray(y_m, dtype=np.float64)) / self.resolution_m
        return u, v

    def cell_index(self, x_m: ArrayLike, y_m: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """World (x, y) metres → (column, row) of the cell each point lies in: the floor of
        :meth:`world_to_pixel`, int64; not clipped (a point off the grid gets an index off it)."""
        u, v = self.world_to_pixel(x_m, y_m)
        return np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)

    def pixel_to_world(self, u: ArrayLike, v: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Continuous pixel (u = column, v = row) → world (x, y) metres. Inverse of world_to_pixel."""
        x = self.origin_x_m + np.asarray(u, dtype=np.float64) * self.resolution_m
        y = self.origin_y_m - np.asarray(v, dtype=np.float64) * self.resolution_m
        return x, y

    def to_dict(self) -> dict[str, float | int]:
        return {
            "origin_x_m": self.origin_x_m,
            "origin_y_m": self.origin_y_m,
            "resolution_m": self.resolution_m,
            "width_px": self.width_px,
            "height_px": self.height_px,
        }

    @classmethod
    def from_dict(cls, d: dict[str, float | int]) -> Grid:
        return cls(
            float(d["origin_x_m"]),
            float(d["origin_y_m"]),
            float(d["resolution_m"]),
            int(d["width_px"]),
            int(d["height_px"]),
        )


def crop_size_px(size_m: float, resolution_m: float) -> int:
    """Number of pixels along a crop side: ``round(size_m / resolution_m)``."""
    n = round(size_m / resolution_m)
    if n <= 0:
        raise ValueError(f"crop size {size_m} m is smaller than one pixel of {resolution_m} m")
    return n


def crop_pixel_to_vehicle(
    i: ArrayLike, j: ArrayLike, size_px: int, resolution_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Continuous crop pixel (row i, column j; centres at +0.5) → vehicle (x forward, y left) m."""
    x = (size_px / 2.0 - np.asarray(i, dtype=np.float64)) * resolution_m
    y = (size_px / 2.0 - np.asarray(j, dtype=np.float64)) * resolution_m
    return x, y


def vehicle_to_crop_pixel(
    x_m: ArrayLike, y_m: ArrayLike, size_px: int, resolution_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Vehicle (x forward, y left) metres → continuous crop pixel (row i, column j)."""
    i = size_px / 2.0 - np.asarray(x_m, dtype=np.float64) / resolution_m
    j = size_px / 2.0 - np.asarray(y_m, dtype=np.float64) / resolution_m
    return i, j


def crop_affine(
    grid: Grid, x_m: float, y_m: float, yaw_rad: float, size_px: int, resolution_m: float
) -> NDArray[np.float64]:
    """2×3 affine taking crop pixel indices (j, i) — cv2 convention, centre at the integer —
    to store pixel indices (column, row) in the same convention. For cv2 ``WARP_INVERSE_MAP``.
    """
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    r, g = resolution_m, grid.resolution_m
    # crop index (j, i) → vehicle: x_v = (S/2 - i - 0.5) r, y_v = (S/2 - j - 0.5) r
    # vehicle → world: x = x_m + c x_v - s y_v ; y = y_m + s x_v + c y_v
    # world → store index: col = (x - x0)/g - 0.5 ; row = (y0 - y)/g - 0.5
    h = size_px / 2.0 - 0.5
    # x = x_m + c r (h - i) - s r (h - j)
    # y = y_m + s r (h - i) + c r (h - j)
    ax_j, ax_i, ax_0 = s * r, -c * r, x_m + (c - s) * r * h
    ay_j, ay_i, ay_0 = -c * r, -s * r, y_m + (s + c) * r * h
    return np.array(
        [
            [ax_j / g, ax_i / g, (ax_0 - grid.origin_x_m) / g - 0.5],
            [-ay_j / g, -ay_i / g, (grid.origin_y_m - ay_0) / g - 0.5],
        ],
        dtype=np.float64,
    )
