"""Maps: OSM / HD-map vectors → per-class rasters → zarr tile stores → rotated crops."""

from uvilar.maps.grid import Grid, crop_pixel_to_vehicle, vehicle_to_crop_pixel
from uvilar.maps.store import TileStore, open_store

__all__ = ["Grid", "TileStore", "crop_pixel_to_vehicle", "open_store", "vehicle_to_crop_pixel"]
