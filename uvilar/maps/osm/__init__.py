"""OpenStreetMap source: pyosmium streaming reader → projected, classified features.

``SOURCE`` is the ``osm`` map-source plugin (:mod:`uvilar.maps.sources`, entry point
``osm = "uvilar.maps.osm:SOURCE"``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from uvilar.maps.osm.reader import SUFFIXES, OsmSource


class OsmPlugin:
    """``--source osm``: an OSM extract (.osm.pbf, .osm, .osm.gz, .osm.bz2, .osm.xz, .opl); no options."""

    name = "osm"
    summary = "OpenStreetMap extract, streamed with pyosmium (taxonomy: tag rules; default osm-navigation)"
    suffixes = tuple(s for s in SUFFIXES if s != ".pbf")  # a bare .pbf may be another protobuf
    extra: str | None = None

    def open(
        self,
        path: Path,
        *,
        taxonomy: Path | None,
        crs: str | None,
        bbox_lonlat: tuple[float, float, float, float] | None,
        options: Mapping[str, str],
    ) -> OsmSource:
        """An :class:`OsmSource` over ``path`` (``taxonomy``: a tag-rule file, default osm-navigation)."""
        from uvilar.maps.sources import check_options
        from uvilar.maps.taxonomy import Taxonomy

        check_options(self.name, options, ())
        return OsmSource(
            path, taxonomy=Taxonomy.from_file(taxonomy) if taxonomy else None, crs=crs, bbox_lonlat=bbox_lonlat
        )


SOURCE = OsmPlugin()

__all__ = ["SOURCE", "OsmPlugin", "OsmSource"]
