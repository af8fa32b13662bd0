"""OpenStreetMap source: pyosmium streaming reader → projected, classified features."""

from uvilar.maps.osm.reader import OsmSource

__all__ = ["OsmSource"]
