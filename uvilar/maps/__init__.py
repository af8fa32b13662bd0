"""Maps: OSM / HD-map vectors → per-class rasters → zarr tile stores → rotated crops.

The names below are imported on first use, so that importing one stage (e.g. a build worker's
:mod:`uvilar.maps.blocks`) does not load zarr.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Grid": "uvilar.maps.grid",
    "crop_pixel_to_vehicle": "uvilar.maps.grid",
    "vehicle_to_crop_pixel": "uvilar.maps.grid",
    "TileStore": "uvilar.maps.store",
    "open_store": "uvilar.maps.store",
}

__all__ = ["Grid", "TileStore", "crop_pixel_to_vehicle", "open_store", "vehicle_to_crop_pixel"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'uvilar.maps' has no attribute {name!r}")
