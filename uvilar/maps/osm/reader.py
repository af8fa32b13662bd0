"""Stream an OSM extract with pyosmium and classify its elements with a taxonomy.

``osmium.FileProcessor(path).with_locations().with_areas()`` streams nodes, ways and
assembled multipolygon areas; only the elements whose tags some rule looks at reach
Python (a C++ key filter). Each matching element becomes a :class:`Feature` projected
to the metric CRS. Nothing is held beyond the element at hand.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import osmium

from uvilar.errors import UvilarError
from uvilar.io import file_sha256
from uvilar.maps.features import Feature, RawFeatures
from uvilar.maps.projection import Projector
from uvilar.maps.taxonomy import MATCH_CACHE_SIZE, ClassInfo, TagMatcher, Taxonomy, default_osm_taxonomy

_log = logging.getLogger(__name__)

EXTRACT_MARGIN_M = 250.0
# what libosmium raises for a bad file: a parse or decode error; a coordinate that is not a
# number (lat="abc" in XML) is an InvalidLocationError from the parser itself
_READ_ERRORS = (RuntimeError, ValueError, osmium.InvalidLocationError)
RAW_BATCH = 4096  # features per batch of raw (unprojected) features
SUFFIXES = (".osm.pbf", ".pbf", ".osm", ".osm.gz", ".osm.bz2", ".osm.xz", ".opl")


def check_osm_file(path: Path) -> None:
    """Raise a clear error unless ``path`` is an existing OSM file of a supported type."""
    if not path.exists():
        raise UvilarError(f"OSM file {path} does not exist; pass an .osm.pbf / .osm(.gz|.bz2) extract")
    if not path.is_file():
        raise UvilarError(f"{path} is not a file; pass an .osm.pbf / .osm(.gz|.bz2) extract")
    if not any(path.name.endswith(s) for s in SUFFIXES):
        raise UvilarError(f"{path.name} is not an OSM file type uvilar reads; supported endings: {', '.join(SUFFIXES)}")
    if path.stat().st_size == 0:
        raise UvilarError(f"OSM file {path} is empty; download the extract again")


def data_bounds_lonlat(path: Path) -> tuple[tuple[float, float, float, float], bool]:
    """((west, south, east, north), from_header) of the extract: its header box, else a
    pass over its nodes."""
    try:
        box = osmium.io.Reader(str(path), osmium.osm.osm_entity_bits.NOTHING).header().box()
    except _READ_ERRORS as e:
        raise UvilarError(
            f"cannot read OSM file {path}: {e}; the file is corrupt or truncated, download it again (or fix it)"
        ) from None
    if box.valid():
        return (box.bottom_left.lon, box.bottom_left.lat, box.top_right.lon, box.top_right.lat), True
    west = south = np.inf
    east = north = -np.inf
    try:
        for n in osmium.FileProcessor(str(path), osmium.osm.NODE):
            assert isinstance(n, osmium.osm.Node)
            loc = n.location
            if loc.valid():
                west, east = min(west, loc.lon), max(east, loc.lon)
                south, north = min(south, loc.lat), max(north, loc.lat)
    except _READ_ERRORS as e:
        raise UvilarError(
            f"cannot read OSM file {path}: {e}; the file is corrupt or truncated, download it again (or fix it)"
        ) from None
    if not np.isfinite(west):
        raise UvilarError(f"OSM file {path} contains no nodes; is it the right extract?")
    return (float(west), float(south), float(east), float(north)), False


class _TypeCounter:
    """Counts the ways and relations that the key filter drops (the loop counts the others)."""

    def __init__(self) -> None:
        self.ways = 0
        self.relations = 0

    def way(self, _: Any) -> None:
        self.ways += 1

    def relation(self, _: Any) -> None:
        self.relations += 1


class OsmSource:
    """A :class:`~uvilar.maps.features.FeatureSource` over an OSM extract.

    crs: a projected metric CRS, or None for a local transverse Mercator centred on the
    data. bbox_lonlat: optional (west, south, east, north) to restrict the map.
    """

    def __init__(
        self,
        path: str | Path,
        taxonomy: Taxonomy | None = None,
        crs: str | None = None,
        bbox_lonlat: tuple[float, float, float, float] | None = None,
    ) -> None:
        self.path = Path(path)
        check_osm_file(self.path)
        self.taxonomy = taxonomy or default_osm_taxonomy()
        data_box, self._has_header_box = data_bounds_lonlat(self.path)
        if bbox_lonlat is not None:
            w, s, e, n = bbox_lonlat
            if not (w < e and s < n and -180 <= w and e <= 180 and -90 <= s and n <= 90):
                raise UvilarError(
                    f"--bbox {bbox_lonlat} is not west,south,east,north in degrees with west < east and south < north"
                )
            dw, ds, de, dn = data_box
            if e <= dw or w >= de or n <= ds or s >= dn:
                raise UvilarError(
                    f"--bbox {bbox_lonlat} does not overlap the extract's extent "
                    f"({dw:.5f},{ds:.5f},{de:.5f},{dn:.5f}); give a --bbox inside it"
                )
        self.bbox_lonlat = bbox_lonlat
        box = bbox_lonlat or data_box
        self.projector = Projector(crs) if crs else Projector.for_bounds(*box)
        self.projector.check_fits(*box)
        self._data_box = data_box
        self._sha256: str | None = None

    @property
    def crs(self) -> str:
        return self.projector.crs

    @property
    def classes(self) -> tuple[ClassInfo, ...]:
        return self.taxonomy.classes

    def clip_box_m(self) -> tuple[float, float, float, float] | None:
        """The map's limits in the CRS: the --bbox, else the extract's own box + a margin.

        Extracts carry whole ways and relations that reach far outside their region (a
        forest multipolygon, a long river); beyond the extract's box they are incomplete,
        so the map stops ``EXTRACT_MARGIN_M`` past it. None for an extract without a box.
        """
        if self.bbox_lonlat is not None:
            w, s, e, n = self.bbox_lonlat
            margin = 0.0
        elif self._has_header_box:
            w, s, e, n = self._data_box
            margin = EXTRACT_MARGIN_M
        else:
            return None
        lon = np.array([w, e, e, w, (w + e) / 2, (w + e) / 2])
        lat = np.array([s, s, n, n, s, n])
        x, y = self.projector.forward(lon, lat)
        return (float(x.min()) - margin, float(y.min()) - margin, float(x.max()) + margin, float(y.max()) + margin)

    def bounds(self) -> tuple[float, float, float, float]:
        box = self.bbox_lonlat or self._data_box
        w, s, e, n = box
        x, y = self.projector.forward(np.array([w, e, e, w]), np.array([s, s, n, n]))
        return (float(x.min()), float(y.min()), float(x.max()), float(y.max()))

    def describe(self) -> dict[str, Any]:
        if self._sha256 is None:
            self._sha256 = file_sha256(self.path)
        return {
            "kind": "osm",
            "path": str(self.path.resolve()),
            "sha256": self._sha256,
            "bytes": self.path.stat().st_size,
            "bbox_lonlat": list(self.bbox_lonlat) if self.bbox_lonlat else None,
            "data_bounds_lonlat": list(self._data_box),
            "taxonomy": self.taxonomy.source,
            "attribution": "© OpenStreetMap contributors (ODbL 1.0)",
        }

    def features(self) -> Iterator[Feature]:
        """Stream the features; a PBF that ends early (:meth:`_check_complete`) is an error."""
        counts = _TypeCounter()
        yield from self._features(counts)
        self._check_complete(counts)

    def _check_complete(self, counts: _TypeCounter) -> None:
        """A PBF is nodes, then ways, then relations, in blocks: one cut at a block boundary
        (an interrupted download) reads cleanly and only lacks its tail. With no ways and no
        relations it is no map: refused; with ways but no relations (a regional extract
        always has some) it is reported, with the counts."""
        if not self.path.name.endswith(".pbf"):
            return  # XML and OPL files end with a closing line; a cut one does not parse
        if counts.ways == 0 and counts.relations == 0:
            raise UvilarError(
                f"OSM file {self.path} has no ways or relations: it looks cut short "
                "(e.g. an interrupted download); download the extract again"
            )
        if counts.relations == 0 and self._has_header_box:
            _log.warning(
                "OSM file %s ends after its %d ways, with no relations: it may be cut short (e.g. an "
                "interrupted download); if areas are missing, download it again",
                self.path,
                counts.ways,
            )

    def _features(self, counts: _TypeCounter) -> Iterator[Feature]:
        for raw in self._raw_batches(counts, RAW_BATCH):
            yield from raw.features()

    def raw_batches(self, batch_features: int = RAW_BATCH) -> Iterator[RawFeatures]:
        """:meth:`features` as batches of ``batch_features`` features (the last one smaller), in
        the same order, with their geometry still WKB in lon/lat as libosmium built it:
        :meth:`RawFeatures.features` projects a batch (in any process)."""
        counts = _TypeCounter()
        yield from self._raw_batches(counts, batch_features)
        self._check_complete(counts)

    def _raw_batches(self, counts: _TypeCounter, batch_features: int) -> Iterator[RawFeatures]:
        tax = self.taxonomy
        match_point, match_line, match_area = (tax.matcher(g) for g in ("point", "line", "area"))
        keys = sorted(tax.keys_for("line") | tax.keys_for("area") | tax.keys_for("point"))
        classes_point, classes_line, classes_area = (_Classes(m) for m in (match_point, match_line, match_area))
        processor = (
            osmium.FileProcessor(str(self.path))
            .with_locations()
            .with_areas()
            .with_filter(osmium.filter.KeyFilter(*keys))
            .handler_for_filtered(counts)
        )
        factory = osmium.geom.WKBFactory()
        all_nodes = osmium.geom.use_nodes.ALL  # keep repeated nodes, as the way lists them
        batch = RawFeatures(self.crs)
        try:
            for obj in processor:
                if isinstance(obj, osmium.osm.Node):
                    matches = classes_point(obj.tags)
                    if not matches or not obj.location.valid():
                        continue
                    wkb = factory.create_point(obj.location)
                    sid = f"n{obj.id}"
                elif isinstance(obj, osmium.osm.Way):
                    counts.ways += 1
                    if obj.tags.get("area") == "yes":
                        continue  # an area, drawn from its assembled polygon
                    matches = classes_line(obj.tags)
                    if not matches:
                        continue
                    try:
                        wkb = factory.create_linestring(obj, use_nodes=all_nodes)
                    except (osmium.InvalidLocationError, RuntimeError):
                        continue  # nodes cut off by the extract's boundary, or fewer than two
                    sid = f"w{obj.id}"
                elif isinstance(obj, osmium.osm.Area):
                    matches = classes_area(obj.tags)
                    if not matches:
                        continue
                    try:
                        wkb = factory.create_multipolygon(obj)
                    except (osmium.InvalidLocationError, RuntimeError):
                        continue  # nodes cut off by the extract's boundary, or no complete ring
                    sid = f"w{obj.orig_id()}" if obj.from_way() else f"r{obj.orig_id()}"
                else:
                    if isinstance(obj, osmium.osm.Relation):
                        counts.relations += 1
                    continue
                g = len(batch.wkb)
                batch.wkb.append(wkb)
                for class_index, width in matches:
                    batch.add(g, class_index, width, sid)
                    if len(batch.class_index) >= batch_features:
                        yield batch
                        batch = RawFeatures(self.crs)
                        batch.wkb.append(wkb)  # the element's other classes, if any, come next
                        g = 0
        except _READ_ERRORS as e:
            raise UvilarError(
                f"cannot read OSM file {self.path}: {e}; the file is corrupt or "
                "truncated, download it again (or fix it)"
            ) from None
        if batch.class_index:
            yield batch


class _Classes:
    """A matcher's answer for an element's tags, found from the values of the matcher's keys only, looked
    up by key in libosmium (turning every tag into a dict in Python was half the read stage's time), and
    remembered per combination of those values: the matcher's own answer, without its per-call dict and
    sort."""

    def __init__(self, match: TagMatcher) -> None:
        self.match, self.keys = match, tuple(sorted(match.keys))
        self._memo: dict[tuple[str | None, ...], tuple[tuple[int, float], ...]] = {}

    def __call__(self, tags: osmium.osm.TagList) -> tuple[tuple[int, float], ...]:
        values = tuple(map(tags.get, self.keys))
        hit = self._memo.get(values)
        if hit is None:
            hit = self.match({k: v for k, v in zip(self.keys, values, strict=True) if v is not None})
            if len(self._memo) >= MATCH_CACHE_SIZE:
                self._memo.clear()
            self._memo[values] = hit
        return hit
