"""Map features: what every map source (OSM, nuScenes HD maps, …) hands the rasterizer.

A source yields :class:`Feature` records already projected to the store's metric CRS;
the build stage never needs to know where they came from.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

from shapely.geometry.base import BaseGeometry

from uvilar.maps.taxonomy import ClassInfo


@dataclass(frozen=True)
class Feature:
    """One map element of one class, in the store CRS (metres).

    geometry: Polygon/MultiPolygon for ``area`` classes (holes are honoured),
    LineString/MultiLineString for ``line`` classes, Point/MultiPoint for ``point``
    classes. ``width_m``: the drawn width of a line, or the diameter of a point's disc;
    for an area class with ``width_m > 0`` only the outline is drawn, with that width.
    """

    class_index: int
    geometry: BaseGeometry
    width_m: float = 0.0
    source_id: str = ""


class FeatureSource(Protocol):
    """A streaming map source. ``features()`` may be called more than once."""

    @property
    def crs(self) -> str:
        """pyproj-readable CRS of the feature coordinates."""
        ...

    @property
    def classes(self) -> tuple[ClassInfo, ...]:
        """The store's channels, in order; ``Feature.class_index`` indexes this."""
        ...

    def bounds(self) -> tuple[float, float, float, float]:
        """(min_x, min_y, max_x, max_y) of the data in the CRS, metres."""
        ...

    def clip_box_m(self) -> tuple[float, float, float, float] | None:
        """(min_x, min_y, max_x, max_y) in the CRS, metres, where the map stops (features are cut
        there), e.g. an OSM extract's box; None: no limit, the map covers every feature."""
        ...

    def features(self) -> Iterator[Feature]:
        """Stream the features; never materialise the whole source."""
        ...

    def describe(self) -> dict[str, Any]:
        """Source metadata for the store: kind, path, sha256 and anything needed to reproduce."""
        ...
