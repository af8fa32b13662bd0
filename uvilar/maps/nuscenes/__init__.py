"""nuScenes HD maps (map expansion v1.3) as a tile-store source, read with nuscenes-devkit.

``NuScenesMapSource(dataroot, map_name)`` (:mod:`.source`) streams features for the shared build
(:func:`uvilar.maps.build.build_store`); :mod:`.devkit` opens an expansion file with the devkit,
turning its failures into clear errors; :mod:`.crs` relates each map's frame to WGS84;
:mod:`.taxonomy` maps devkit layers to channels (default ``taxonomies/nuscenes-hd.json``);
:func:`build_nuscenes` (:mod:`.build`) builds one map's store or all four.

The devkit (with matplotlib) is imported only when a source is first used, so that
``uvilar --help`` and the frame conversions stay fast.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from uvilar.maps.nuscenes.crs import MAP_NAMES, MapFrame, map_crs
from uvilar.maps.nuscenes.taxonomy import HDTaxonomy, default_hd_taxonomy

if TYPE_CHECKING:
    from uvilar.maps.nuscenes.build import build_nuscenes
    from uvilar.maps.nuscenes.source import (
        NuScenesMapSource,
        NuScenesSourceConfig,
        nuscenes_sources,
    )

_LAZY = {
    "NuScenesMapSource": "source",
    "NuScenesSourceConfig": "source",
    "nuscenes_sources": "source",
    "build_nuscenes": "build",
}

__all__ = [
    "MAP_NAMES",
    "HDTaxonomy",
    "MapFrame",
    "NuScenesMapSource",
    "NuScenesSourceConfig",
    "build_nuscenes",
    "default_hd_taxonomy",
    "map_crs",
    "nuscenes_sources",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"uvilar.maps.nuscenes.{module}"), name)
