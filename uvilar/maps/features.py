"""Map features: what every map source (OSM, nuScenes HD maps, …) hands the rasterizer.

A source yields :class:`Feature` records already projected to the store's metric CRS;
the build stage never needs to know where they came from.
"""

from __future__ import annotations

import binascii
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry.base import BaseGeometry

from uvilar.maps.taxonomy import ClassInfo
from uvilar.proj import transform_xy, transformer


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


@dataclass
class RawFeatures:
    """A batch of features before projection: the WKB (WGS84 lon/lat degrees, e.g. as libosmium
    builds it) of each element and, per feature, its element, class and width. Picklable and free
    of the source's reader, so that build workers project it (:meth:`features`)."""

    crs: str
    wkb: list[str] = field(default_factory=list)  # hex WKB, lon/lat degrees
    geometry: list[int] = field(default_factory=list)  # per feature: its element in ``wkb``
    class_index: list[int] = field(default_factory=list)
    width_m: list[float] = field(default_factory=list)
    source_id: list[str] = field(default_factory=list)

    def add(self, geometry: int, class_index: int, width_m: float, source_id: str) -> None:
        self.geometry.append(geometry)
        self.class_index.append(class_index)
        self.width_m.append(width_m)
        self.source_id.append(source_id)

    def __len__(self) -> int:
        return len(self.class_index)

    def geometries(self) -> NDArray[np.object_]:
        """Each element's geometry (lon/lat degrees), parsed in one vectorized call. The hex is decoded
        here first: GEOS reads binary WKB ~7× faster than hex (0.04 s vs 0.3 s for Monaco's 52,850)."""
        geoms: NDArray[np.object_] = shapely.from_wkb(np.array([binascii.unhexlify(w) for w in self.wkb], dtype=object))
        return geoms

    def features(self) -> list[Feature]:
        """The batch's features projected to ``crs``: one vectorized WKB parse and one projection
        call for all vertices of the batch."""
        if not self.class_index:
            return []
        geoms = self.geometries()
        # libosmium writes every area as a multipolygon; one of a single polygon is that polygon, as
        # the features of a source that assembles its own geometry have always been
        single = (shapely.get_type_id(geoms) == 6) & (shapely.get_num_geometries(geoms) == 1)
        geoms[single] = shapely.get_geometry(geoms[single], 0)
        fwd = transformer("EPSG:4326", self.crs)

        def project(lonlat: NDArray[np.float64]) -> NDArray[np.float64]:
            x, y = transform_xy(fwd, lonlat[:, 0], lonlat[:, 1])
            return np.stack([x, y], axis=1)

        geoms = shapely.transform(geoms, project)
        return [
            Feature(k, geoms[g], w, sid)
            for g, k, w, sid in zip(self.geometry, self.class_index, self.width_m, self.source_id, strict=True)
        ]
