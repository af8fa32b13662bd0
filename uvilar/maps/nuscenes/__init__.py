"""nuScenes HD maps (map expansion v1.3) as a tile-store source, read with nuscenes-devkit.

``NuScenesMapSource(dataroot, map_name)`` streams features for the shared build
(:func:`uvilar.maps.build.build_store`); :mod:`.frame` relates each map's frame to WGS84;
:mod:`.taxonomy` maps devkit layers to channels (default ``taxonomies/nuscenes-hd.json``).
"""

from uvilar.maps.nuscenes.frame import MAP_NAMES, MapFrame, map_crs
from uvilar.maps.nuscenes.source import NuScenesMapSource, NuScenesSourceConfig, nuscenes_sources
from uvilar.maps.nuscenes.taxonomy import HDTaxonomy, default_hd_taxonomy

__all__ = ["MAP_NAMES", "HDTaxonomy", "MapFrame", "NuScenesMapSource", "NuScenesSourceConfig",
           "default_hd_taxonomy", "map_crs", "nuscenes_sources"]
