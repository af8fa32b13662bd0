"""Lanelet2 HD maps (``.osm`` XML with lanelet relations) as a tile-store source, read with pyosmium.

A Lanelet2 map is OSM XML with its own conventions (lanelet2_core's tagging docs): ways are
*linestrings* whose ``type`` / ``subtype`` tags say what they are (``line_thin`` / ``line_thick``
``solid`` / ``dashed`` markings, ``curbstone``, ``road_border``, ``stop_line``, ``virtual`` …);
relations of ``type=lanelet`` name a ``left`` and a ``right`` bound (ways) and a ``subtype``
(``road`` when absent, ``crosswalk``, ``bicycle_lane`` …); ``type=multipolygon`` relations are
areas (``outer`` / ``inner`` ways); ``type=regulatory_element`` relations tie traffic rules to
them. Coordinates are WGS84; lanelet2_io loads a map with a projector built on an *origin*
(``lanelet2.io.Origin(lat, lon)``), by default ``UtmProjector``: UTM of the origin's zone with the
origin's UTM coordinates subtracted. A store built here uses exactly that frame as its CRS
(:func:`utm_offset_crs`), so that poses recorded in the map's lanelet2 frame need no conversion.
The origin comes from ``--source-option origin=LAT,LON``, else from a ``<geoReference>`` element
in the file (a PROJ string, as CARMA's converter writes), else ``--crs`` gives the store's CRS.

The classes come from a rule taxonomy (default ``taxonomies/lanelet2-hd.json``, whose
``description`` documents the extractors; :class:`VectorTaxonomy`, shared with the Argoverse 2
source). The ``lanelet2`` package is optional: ``--source-option validate=yes`` loads the map with
it too and logs what its loader reports.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import stat
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata, resources
from pathlib import Path
from typing import IO, Any

import numpy as np
import osmium
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString, Polygon
from shapely.geometry.base import BaseGeometry

from uvilar.errors import UvilarError, require
from uvilar.io import brief, file_sha256, open_input, short
from uvilar.maps.features import Feature
from uvilar.maps.taxonomy import ClassInfo, check_color, check_width_m, class_entries, read_taxonomy_file
from uvilar.proj import transform_xy, transformer

_log = logging.getLogger(__name__)

MAX_MAP_BYTES = 2 << 30  # far above any city's Lanelet2 map (tens of MB), far below what exhausts memory
GEOREF_SCAN_BYTES = 1 << 16  # a <geoReference> element is looked for in the file's first 64 KiB
BOUNDS_MARGIN_M = 2.0
CENTRELINE_STEP_M = 1.0  # the bounds are resampled at most this far apart for a centreline
ORIGIN_FAR_M = 100_000.0  # data this far from the origin: the origin is most likely wrong
_OSM_ERRORS = (RuntimeError, ValueError, osmium.InvalidLocationError)
_GEOREF = re.compile(
    rb"<\s*geo_?reference\s*>\s*(?:<!\[CDATA\[)?(.*?)(?:\]\]>)?\s*<\s*/\s*geo_?reference\s*>", re.I | re.S
)


# --- a rule taxonomy: classes fed by named extractors whose elements match tag rules -------------
@dataclass(frozen=True)
class ExtractRule:
    """One rule of a class: the extractor that finds elements, the tags they must have
    (key → allowed values; every key must match) and the drawn width of a line."""

    extract: str
    tags: tuple[tuple[str, frozenset[str]], ...] = ()
    width_m: float = 0.0

    def matches(self, tags: Mapping[str, str]) -> bool:
        return all(tags.get(k) in values for k, values in self.tags)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"extract": self.extract, "tags": {k: sorted(v) for k, v in self.tags}}
        if self.width_m:
            d["width_m"] = self.width_m
        return d


@dataclass(frozen=True)
class VectorClass:
    """One channel: its name, geometry kind (``area`` / ``line``), colour and rules."""

    name: str
    kind: str
    rules: tuple[ExtractRule, ...]
    color: str = "#888888"

    def info(self) -> ClassInfo:
        return ClassInfo(self.name, self.kind, {"rules": [r.to_dict() for r in self.rules]}, self.color)


@dataclass(frozen=True)
class VectorTaxonomy:
    """Ordered classes of a vector HD-map source (Lanelet2, Argoverse 2). ``extractors`` maps each
    extractor name the source knows to the kind of geometry it yields (``area`` or ``line``)."""

    name: str
    version: int | None
    vector_classes: tuple[VectorClass, ...]

    @property
    def classes(self) -> tuple[ClassInfo, ...]:
        return tuple(c.info() for c in self.vector_classes)

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.vector_classes]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], extractors: Mapping[str, str], origin: str = "<dict>") -> VectorTaxonomy:
        def bad(msg: str) -> UvilarError:
            return UvilarError(f"invalid HD-map taxonomy {short(origin)}: {msg}")

        out: list[VectorClass] = []
        for c, name in class_entries(d, {"name", "kind", "color", "rules"}, bad):
            rules_in = c.get("rules", [])
            if not isinstance(rules_in, list):
                raise bad(f"class {name!r} 'rules' must be a list of rule objects")
            kind = c.get("kind")
            if kind not in ("area", "line"):
                raise bad(f"class {name!r} has kind {brief(kind)}; allowed: 'area', 'line'")
            rules: list[ExtractRule] = []
            for ri, r in enumerate(rules_in):
                at = f"class {name!r} rule #{ri}"
                if not isinstance(r, Mapping):
                    raise bad(f"{at} must be an object")
                unknown = set(r) - {"extract", "tags", "width_m"}
                if unknown:
                    raise bad(f"{at} has unknown keys {sorted(unknown)}; allowed: extract, tags, width_m")
                extract = r.get("extract")
                if extract not in extractors:
                    raise bad(f"{at} has extract {brief(extract)}; this source knows {sorted(extractors)}")
                if extractors[str(extract)] != kind:
                    raise bad(f"{at}: extract {extract!r} makes {extractors[str(extract)]} geometry, not {kind}")
                tags = r.get("tags", {})
                if not isinstance(tags, Mapping) or not all(
                    isinstance(k, str) and isinstance(v, list) and all(isinstance(x, str) for x in v)
                    for k, v in tags.items()
                ):
                    raise bad(f"{at}: 'tags' must map each key to a list of values (strings)")
                where = f"invalid HD-map taxonomy {short(origin)}: {at} 'width_m'"
                width = check_width_m(r.get("width_m", 0.0), where, zero_ok=kind == "area")
                rules.append(
                    ExtractRule(str(extract), tuple((k, frozenset(v)) for k, v in sorted(tags.items())), width)
                )
            color = check_color(c.get("color", "#888888"), f"invalid HD-map taxonomy {short(origin)}: class {name!r}")
            out.append(VectorClass(name, str(kind), tuple(rules), color))
        version = d.get("version")
        return cls(str(d.get("name", origin)), int(version) if isinstance(version, int) else None, tuple(out))

    @classmethod
    def from_file(cls, path: str | Path, extractors: Mapping[str, str]) -> VectorTaxonomy:
        return cls.from_dict(read_taxonomy_file(path), extractors, origin=str(path))

    @classmethod
    def packaged(cls, name: str, extractors: Mapping[str, str]) -> VectorTaxonomy:
        """A taxonomy shipped in ``uvilar/maps/taxonomies/<name>.json``."""
        text = resources.files("uvilar.maps").joinpath(f"taxonomies/{name}.json").read_text()
        return cls.from_dict(json.loads(text), extractors, origin=name)


# --- options and frames shared by the vector HD-map sources ---------------------------------------
def check_options(options: Mapping[str, str], accepted: Mapping[str, str], source: str) -> dict[str, str]:
    """``options`` if every key is one ``source`` accepts (``accepted``: key → what it takes), else
    a one-line error listing them."""
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        listed = "; ".join(f"{k}={v}" for k, v in accepted.items())
        raise UvilarError(f"unknown --source-option {', '.join(map(repr, unknown))} for {source}; it accepts: {listed}")
    return dict(options)


def parse_lat_lon(text: str, what: str) -> tuple[float, float]:
    """``"LAT,LON"`` (degrees) → (lat, lon); a one-line error for anything else."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        lat, lon = float(parts[0]), float(parts[1])
    except ValueError:
        raise UvilarError(f"{what} {short(text)} is not LAT,LON in degrees (e.g. 49.0,8.4)") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and -80 <= lat <= 84 and -180 <= lon <= 180):
        raise UvilarError(f"{what} {short(text)} is outside the UTM range (latitude -80..84, longitude -180..180)")
    return lat, lon


def utm_zone(lat_deg: float, lon_deg: float) -> int:
    """The standard UTM zone of a point (with the Norway and Svalbard exceptions, as GeographicLib's
    ``UTMUPS::StandardZone``, which lanelet2's ``UtmProjector`` uses)."""
    lon = ((lon_deg + 180.0) % 360.0) - 180.0
    zone = math.floor((lon + 180.0) / 6.0) % 60 + 1
    if 56.0 <= lat_deg < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    if 72.0 <= lat_deg < 84.0 and 0.0 <= lon < 42.0:
        zone = 2 * int((lon + 3.0) / 12.0) + 31
    return zone


def utm_offset_crs(lat_deg: float, lon_deg: float, zone: int | None = None) -> str:
    """PROJ string of "UTM minus the origin's UTM coordinates": the frame of lanelet2's
    ``UtmProjector(Origin(lat, lon))`` and of an Argoverse 2 city (``zone`` given: the city's).

    A transverse Mercator with the zone's central meridian and scale, whose false easting and
    northing put the origin at (0, 0)."""
    zone = zone or utm_zone(lat_deg, lon_deg)
    south = lat_deg < 0
    utm = f"+proj=utm +zone={zone}{' +south' if south else ''} +ellps=WGS84 +units=m +no_defs +type=crs"
    e0, n0 = transform_xy(transformer("EPSG:4326", utm), lon_deg, lat_deg)
    x_0 = 500000.0 - float(e0)
    y_0 = (10_000_000.0 if south else 0.0) - float(n0)
    return (
        f"+proj=tmerc +lat_0=0 +lon_0={6 * zone - 183} +k=0.9996 +x_0={x_0!r} +y_0={y_0!r} "
        "+ellps=WGS84 +units=m +no_defs +type=crs"
    )


_MGRS_GRID = re.compile(r"^(\d{1,2})([C-HJ-NP-X])([A-HJ-NP-Z])([A-HJ-NP-V])$")
_MGRS_COLUMNS = "ABCDEFGHJKLMNPQRSTUVWXYZ"
_MGRS_ROWS = "ABCDEFGHJKLMNPQRSTUV"
_MGRS_BANDS = "CDEFGHJKLMNPQRSTUVWX"


def mgrs_square(zone: int, easting_m: float, northing_m: float, lat_deg: float) -> str:
    """The MGRS grid zone and 100 km square (``54SUE``) of a UTM position (northing with the false
    northing of the southern hemisphere); ``lat_deg`` gives the latitude band."""
    band = _MGRS_BANDS[min(19, max(0, math.floor((lat_deg + 80.0) / 8.0)))]
    column = _MGRS_COLUMNS[((zone - 1) % 3) * 8 + math.floor(easting_m / 1e5) - 1]
    row = _MGRS_ROWS[(math.floor(northing_m / 1e5) + (5 if zone % 2 == 0 else 0)) % 20]
    return f"{zone}{band}{column}{row}"


def mgrs_crs(grid: str, lon_deg: float, lat_deg: float, path: Path) -> str:
    """PROJ string of Autoware's MGRS frame of ``grid`` (``54SUE``): UTM of the zone minus the 100 km
    square's corner (Autoware's ``MGRSProjector``: x, y = UTM easting, northing mod 100 km). The map at
    (``lon_deg``, ``lat_deg``) must lie in that square, else a one-line error names the square it is in."""
    m = _MGRS_GRID.match(grid.strip().upper())
    if m is None or not 1 <= int(m.group(1)) <= 60:
        raise UvilarError(f"--source-option mgrs={short(grid)} is not an MGRS 100 km square such as 54SUE")
    zone, south = int(m.group(1)), m.group(2) < "N"
    utm = f"+proj=utm +zone={zone}{' +south' if south else ''} +ellps=WGS84 +units=m +no_defs +type=crs"
    e, n = (float(v) for v in transform_xy(transformer("EPSG:4326", utm), lon_deg, lat_deg))
    got = mgrs_square(zone, e, n, lat_deg)
    if not (0 < e < 1e6 and got == f"{zone}{m.group(2)}{m.group(3)}{m.group(4)}"):
        raise UvilarError(
            f"Lanelet2 map {short(path)} lies in MGRS square {got}, not in {grid.strip().upper()}; "
            "give the mgrs_grid of its map_projector_info.yaml"
        )
    x_0 = 500000.0 - math.floor(e / 1e5) * 1e5
    y_0 = (10_000_000.0 if south else 0.0) - math.floor(n / 1e5) * 1e5
    return (
        f"+proj=tmerc +lat_0=0 +lon_0={6 * zone - 183} +k=0.9996 +x_0={x_0!r} +y_0={y_0!r} "
        "+ellps=WGS84 +units=m +no_defs +type=crs"
    )


def bbox_clip_box(
    crs: str, bbox_lonlat: tuple[float, float, float, float] | None
) -> tuple[float, float, float, float] | None:
    """The (min_x, min_y, max_x, max_y) in ``crs`` that holds a --bbox (west, south, east, north)."""
    if bbox_lonlat is None:
        return None
    w, s, e, n = bbox_lonlat
    if not (w < e and s < n and -180 <= w and e <= 180 and -90 <= s and n <= 90):
        raise UvilarError(
            f"--bbox {bbox_lonlat} is not west,south,east,north in degrees with west < east and south < north"
        )
    lon = np.concatenate([np.linspace(w, e, 9), np.linspace(w, e, 9), np.full(9, w), np.full(9, e)])
    lat = np.concatenate([np.full(9, s), np.full(9, n), np.linspace(s, n, 9), np.linspace(s, n, 9)])
    x, y = transform_xy(transformer("EPSG:4326", crs), lon, lat)
    return float(x.min()), float(y.min()), float(x.max()), float(y.max())


def check_map_file(path: Path, what: str, kind: str, max_bytes: int) -> None:
    """Refuse, in one line, a path that is not a regular file of at most ``max_bytes`` (a FIFO is
    never waited on: :func:`uvilar.io.open_input`)."""
    try:
        st = os.stat(path)
    except OSError:
        st = None
    if st is not None and stat.S_ISREG(st.st_mode) and st.st_size > max_bytes:
        raise UvilarError(
            f"{what} {short(path)} is {st.st_size / 2**20:.0f} MiB, more than the {max_bytes >> 20} MiB a {what} "
            "may have; check that it is the right file"
        )
    open_input(path, kind, what).close()
    if st is not None and st.st_size == 0:
        raise UvilarError(f"{what} {short(path)} is empty; download it again")


def polygon_parts(geom: BaseGeometry) -> list[Polygon]:
    """The non-empty polygons of a (possibly invalid, possibly collection) geometry, repaired."""
    if not geom.is_valid:
        geom = shapely.make_valid(geom)
    return [p for p in shapely.get_parts(geom) if isinstance(p, Polygon) and not p.is_empty and p.area > 0]


def area_features(ci: int, polygons: list[Polygon], source_id: str) -> Iterator[Feature]:
    """One class's polygons merged (shared edges leave no seam) → one feature per part."""
    if not polygons:
        return
    merged = shapely.unary_union(polygons)
    for k, part in enumerate(polygon_parts(merged)):
        yield Feature(ci, part, 0.0, f"{source_id}/{k}")


def resample(xy: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """A polyline float64[m, 2] resampled at ``n`` points equally spaced along its length."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(xy[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1)


def centreline(
    left: NDArray[np.float64], right: NDArray[np.float64], step_m: float = CENTRELINE_STEP_M
) -> NDArray[np.float64]:
    """The centreline of two bounds pointing the same way: the mean of both resampled at the same
    arc-length fractions, at most ``step_m`` apart. float64[n, 2]."""
    length = max(float(np.hypot(*np.diff(b, axis=0).T).sum()) for b in (left, right))
    n = max(2, math.ceil(length / step_m) + 1)
    return 0.5 * (resample(left, n) + resample(right, n))


def same_direction(left: NDArray[np.float64], right: NDArray[np.float64]) -> NDArray[np.float64]:
    """``right`` turned to point the way ``left`` does (the ends pair up the shorter way)."""
    straight = np.hypot(*(left[0] - right[0])) + np.hypot(*(left[-1] - right[-1]))
    crossed = np.hypot(*(left[0] - right[-1])) + np.hypot(*(left[-1] - right[0]))
    return right[::-1] if crossed < straight else right


# --- the Lanelet2 file ---------------------------------------------------------------------------
EXTRACTORS = {"lanelets": "area", "areas": "area", "ways": "line", "centrelines": "line"}
OPTIONS = {
    "origin": "LAT,LON (the lanelet2.io.Origin of the map)",
    "mgrs": "GRID, e.g. 54SUE (Autoware's MGRS projector: metres within that 100 km square)",
    "validate": "yes|no (check with the lanelet2 package)",
}


def default_lanelet2_taxonomy() -> VectorTaxonomy:
    """The documented default classes (``lanelet2-hd.json``)."""
    return VectorTaxonomy.packaged("lanelet2-hd", EXTRACTORS)


@dataclass
class _Relation:
    id: int
    tags: dict[str, str]
    members: dict[str, list[int]]  # role → way ids


@dataclass
class Lanelet2Map:
    """The parsed file: node coordinates (lon/lat), ways (node refs and tags) and relations."""

    node_ids: NDArray[np.int64]  # sorted
    node_lonlat: NDArray[np.float64]  # [n, 2], in node_ids' order
    ways: dict[int, tuple[NDArray[np.int64], dict[str, str]]]
    lanelets: list[_Relation] = field(default_factory=list)
    areas: list[_Relation] = field(default_factory=list)
    regulatory_elements: int = 0

    @classmethod
    def read(cls, path: Path) -> Lanelet2Map:
        ids: list[int] = []
        lonlat: list[tuple[float, float]] = []
        ways: dict[int, tuple[NDArray[np.int64], dict[str, str]]] = {}
        lanelets: list[_Relation] = []
        areas: list[_Relation] = []
        regulatory = 0
        deleted = deleted_ids(path)
        try:
            # node locations are looked up here, not by libosmium's index: maps edited in JOSM have
            # negative ids, which that index does not hold
            for obj in osmium.FileProcessor(_osm_input(path)):
                if not isinstance(obj, (osmium.osm.Node, osmium.osm.Way, osmium.osm.Relation)):
                    continue
                if obj.deleted or obj.id in deleted[_KIND_LETTER[type(obj)]]:
                    continue  # deleted (visible="false", or JOSM's action="delete"): lanelet2 skips it too
                if isinstance(obj, osmium.osm.Node):
                    loc = obj.location
                    if loc.valid():
                        ids.append(obj.id)
                        lonlat.append((loc.lon, loc.lat))
                elif isinstance(obj, osmium.osm.Way):
                    ways[obj.id] = (np.array([n.ref for n in obj.nodes], dtype=np.int64), dict(obj.tags))
                elif isinstance(obj, osmium.osm.Relation):
                    tags = dict(obj.tags)
                    kind = tags.get("type")
                    if kind == "regulatory_element":
                        regulatory += 1
                    if kind not in ("lanelet", "multipolygon"):
                        continue
                    members: dict[str, list[int]] = {}
                    for m in obj.members:
                        if m.type == "w":
                            members.setdefault(m.role, []).append(m.ref)
                    (lanelets if kind == "lanelet" else areas).append(_Relation(obj.id, tags, members))
        except _OSM_ERRORS as e:
            raise UvilarError(
                f"cannot read Lanelet2 map {short(path)}: {short(e)}; the XML is malformed or cut short, "
                "fix or download it again"
            ) from None
        node_ids = np.array(ids, dtype=np.int64)
        order = np.argsort(node_ids, kind="stable")
        coords = np.array(lonlat, dtype=np.float64).reshape(-1, 2)
        return cls(node_ids[order], coords[order], ways, lanelets, areas, regulatory)

    def lonlat_of(self, refs: NDArray[np.int64]) -> NDArray[np.float64] | None:
        """The lon/lat of a way's nodes, None when one is not in the file."""
        if not len(self.node_ids) or not len(refs):
            return None
        i = np.clip(np.searchsorted(self.node_ids, refs), 0, len(self.node_ids) - 1)
        if not np.array_equal(self.node_ids[i], refs):
            return None
        result: NDArray[np.float64] = self.node_lonlat[i]
        return result

    def lonlat_bounds(self) -> tuple[float, float, float, float]:
        lo, hi = self.node_lonlat.min(axis=0), self.node_lonlat.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


_KIND_LETTER: dict[type, str] = {osmium.osm.Node: "n", osmium.osm.Way: "w", osmium.osm.Relation: "r"}
_XML_ELEMENT = re.compile(rb"<(node|way|relation)\b([^>]*)>")
_ACTION_DELETE = re.compile(rb"""\baction\s*=\s*(['"])delete\1""")
_XML_ID = re.compile(rb"""\bid\s*=\s*(['"])(-?\d+)\1""")
_SCAN_CHUNK_BYTES = 1 << 20


def deleted_ids(path: Path) -> dict[str, set[int]]:
    """The ids of the nodes (``n``), ways (``w``) and relations (``r``) that an OSM XML file marks
    ``action="delete"`` — JOSM's mark of an element deleted but not yet uploaded, which lanelet2's
    loader skips and libosmium does not report. Streams the file (plain, .gz, .bz2 or .xz) once."""
    import bz2
    import gzip
    import lzma

    out: dict[str, set[int]] = {"n": set(), "w": set(), "r": set()}
    try:
        with open_input(path, "jsonl", "Lanelet2 map") as raw:
            f: IO[bytes] | gzip.GzipFile | bz2.BZ2File | lzma.LZMAFile = raw
            if path.suffix == ".gz":
                f = gzip.GzipFile(fileobj=raw)
            elif path.suffix == ".bz2":
                f = bz2.BZ2File(raw)
            elif path.suffix == ".xz":
                f = lzma.LZMAFile(raw)
            tail = b""
            while chunk := f.read(_SCAN_CHUNK_BYTES):
                data = tail + chunk
                cut = data.rfind(b"<")
                body, tail = (data[:cut], data[cut:]) if cut > 0 else (data, b"")
                if len(tail) > 1 << 16:  # no element's opening tag is that long: not a tag
                    body, tail = data, b""
                for m in _XML_ELEMENT.finditer(body):
                    attrs = m.group(2)
                    found = _XML_ID.search(attrs)
                    if found is not None and _ACTION_DELETE.search(attrs):
                        out[m.group(1)[:1].decode()].add(int(found.group(2)))
            for m in _XML_ELEMENT.finditer(tail):
                found = _XML_ID.search(m.group(2))
                if found is not None and _ACTION_DELETE.search(m.group(2)):
                    out[m.group(1)[:1].decode()].add(int(found.group(2)))
    except (OSError, EOFError, lzma.LZMAError):
        return out  # not readable as such: the OSM reader says what is wrong with it
    return out


def _osm_input(path: Path) -> str | osmium.io.File:
    """The file for libosmium: by its suffix when it has an OSM one, else read as OSM XML."""
    if path.name.endswith((".osm", ".osm.gz", ".osm.bz2", ".osm.xz")):
        return str(path)
    return osmium.io.File(str(path), "osm")


def read_georeference(path: Path) -> str | None:
    """The PROJ string of a ``<geoReference>`` element near the start of the file, if any."""
    with open_input(path, "jsonl", "Lanelet2 map") as f:
        head = f.read(GEOREF_SCAN_BYTES)
    m = _GEOREF.search(head)
    return m.group(1).decode("utf-8", "replace").strip() if m else None


class Lanelet2Source:
    """A :class:`~uvilar.maps.features.FeatureSource` over one Lanelet2 ``.osm`` file.

    The store's CRS: ``crs`` if given, else the lanelet2 ``UtmProjector`` frame of ``origin``
    (lat, lon), else Autoware's MGRS frame of the 100 km square ``mgrs`` (:func:`mgrs_crs`), else
    the file's ``<geoReference>`` PROJ string. Broken references (a lanelet
    naming a way that is not in the file, a way with a missing node) are skipped with one warning
    that counts them; a file with no lanelet relation is refused.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        origin: tuple[float, float] | None = None,
        crs: str | None = None,
        taxonomy: VectorTaxonomy | None = None,
        bbox_lonlat: tuple[float, float, float, float] | None = None,
        validate: bool = False,
        mgrs: str | None = None,
    ) -> None:
        self.path = Path(path)
        check_map_file(self.path, "Lanelet2 map", "jsonl", MAX_MAP_BYTES)
        self.taxonomy = taxonomy or default_lanelet2_taxonomy()
        georef = read_georeference(self.path) if origin is None and crs is None and mgrs is None else None
        if crs is None and origin is None and mgrs is None and georef is None:
            raise UvilarError(
                f"Lanelet2 map {short(self.path)} has no projector origin: pass --source-option origin=LAT,LON "
                "(the lanelet2.io.Origin the map is used with), mgrs=GRID (Autoware) or --crs"
            )
        if origin is not None and mgrs is not None:
            raise UvilarError("--source-option origin and mgrs name two projectors; give one of them")
        self.origin = origin
        self.mgrs = mgrs
        self.map = Lanelet2Map.read(self.path)
        if not self.map.lanelets:
            raise UvilarError(
                f"{short(self.path)} has no lanelet relations (type=lanelet), so it is no Lanelet2 map; "
                "build a plain OpenStreetMap file without --source lanelet2"
            )
        if not len(self.map.node_ids):
            raise UvilarError(
                f"Lanelet2 map {short(self.path)} has no nodes with coordinates; there is nothing to build"
            )
        if crs is not None:
            self._crs = crs
        elif origin is not None:
            self._crs = utm_offset_crs(*origin)
        elif mgrs is not None:
            w, s, e, n = self.map.lonlat_bounds()
            self._crs = mgrs_crs(mgrs, (w + e) / 2, (s + n) / 2, self.path)
        else:
            assert georef is not None
            self._crs = _georef_crs(georef, self.path)
        self._fwd = transformer("EPSG:4326", self._crs)
        self.clip = bbox_clip_box(self._crs, bbox_lonlat)
        self.bbox_lonlat = bbox_lonlat
        self.stats: dict[str, int] = {}
        self._sha256: str | None = None
        self._check_origin()
        if validate:
            self.validation_errors = validate_with_lanelet2(self.path, self._origin_for_lanelet2())

    def __repr__(self) -> str:
        return f"Lanelet2Source({str(self.path)!r}, {len(self.map.lanelets)} lanelets)"

    # --- FeatureSource ----------------------------------------------------------------------------
    @property
    def crs(self) -> str:
        return self._crs

    @property
    def classes(self) -> tuple[ClassInfo, ...]:
        return self.taxonomy.classes

    def bounds(self) -> tuple[float, float, float, float]:
        """(min_x, min_y, max_x, max_y) of every node, plus the widest line and a margin, metres."""
        x, y = transform_xy(self._fwd, self.map.node_lonlat[:, 0], self.map.node_lonlat[:, 1])
        pad = BOUNDS_MARGIN_M + max((r.width_m for c in self.taxonomy.vector_classes for r in c.rules), default=0.0)
        return float(x.min() - pad), float(y.min() - pad), float(x.max() + pad), float(y.max() + pad)

    def clip_box_m(self) -> tuple[float, float, float, float] | None:
        """The --bbox in the CRS; None without one (a Lanelet2 map is whole)."""
        return self.clip

    def describe(self) -> dict[str, Any]:
        if self._sha256 is None:
            self._sha256 = file_sha256(self.path)
        return {
            "kind": "lanelet2",
            "path": str(self.path.resolve()),
            "sha256": self._sha256,
            "origin_lat_lon_deg": list(self.origin) if self.origin else None,
            "mgrs_grid": self.mgrs,
            "frame": "lanelet2 UtmProjector(origin)" if self.origin else "Autoware MGRS" if self.mgrs else "given CRS",
            "bbox_lonlat": list(self.bbox_lonlat) if self.bbox_lonlat else None,
            "reader": f"pyosmium {_version('osmium')}",
            "taxonomy": {"name": self.taxonomy.name, "version": self.taxonomy.version},
        }

    def features(self) -> Iterator[Feature]:
        """Every class's features: areas merged per class, lines way by way / lanelet by lanelet."""
        stats = {"features": 0, "missing_ways": 0, "broken_ways": 0, "lanelets_without_bounds": 0, "repaired": 0}
        self._bad: list[str] = []
        ways = self._projected_ways(stats)
        for ci, cls in enumerate(self.taxonomy.vector_classes):
            if cls.kind == "area":
                polys: list[Polygon] = []
                for rule in cls.rules:
                    polys.extend(self._rule_polygons(rule, ways, stats))
                items: Iterator[Feature] = area_features(ci, polys, cls.name)
            else:
                items = self._lines(ci, cls, ways, stats)
            for f in items:
                stats["features"] += 1
                yield f
        self.stats = stats
        if stats["missing_ways"] or stats["broken_ways"] or stats["lanelets_without_bounds"]:
            _log.warning(
                "Lanelet2 map %s: %d references to ways not in the file, %d ways with nodes not in the file, "
                "%d lanelets without a left and a right bound were skipped (e.g. %s)",
                self.path,
                stats["missing_ways"],
                stats["broken_ways"],
                stats["lanelets_without_bounds"],
                "; ".join(self._bad[:3]),
            )

    # --- geometry ---------------------------------------------------------------------------------
    def _projected_ways(self, stats: dict[str, int]) -> dict[int, NDArray[np.float64] | None]:
        """Way id → its nodes in the CRS, float64[n, 2] (None: a node is missing), all projected at once."""
        refs = {wid: self.map.lonlat_of(nodes) for wid, (nodes, _) in self.map.ways.items()}
        good = [wid for wid, ll in refs.items() if ll is not None and len(ll) >= 2]
        out: dict[int, NDArray[np.float64] | None] = {wid: None for wid in refs}
        if good:
            arrays = [refs[w] for w in good]
            flat = np.concatenate([a for a in arrays if a is not None])
            x, y = transform_xy(self._fwd, flat[:, 0], flat[:, 1])
            xy = np.stack([x, y], axis=1)
            start = 0
            for wid, a in zip(good, arrays, strict=True):
                n = len(a) if a is not None else 0
                out[wid] = xy[start : start + n]
                start += n
        broken = [wid for wid in refs if out[wid] is None]
        stats["broken_ways"] = len(broken)
        self._bad.extend(f"way {w} names a node not in the file" for w in broken[:3])
        return out

    def _way(
        self, rel: _Relation, wid: int, ways: dict[int, NDArray[np.float64] | None], stats: dict[str, int]
    ) -> NDArray[np.float64] | None:
        if wid not in ways:
            stats["missing_ways"] += 1
            if len(self._bad) < 6:
                self._bad.append(f"relation {rel.id} names way {wid}, which is not in the file")
            return None
        return ways[wid]

    def _bounds_of(
        self, rel: _Relation, ways: dict[int, NDArray[np.float64] | None], stats: dict[str, int]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        left_ids, right_ids = rel.members.get("left", []), rel.members.get("right", [])
        if len(left_ids) != 1 or len(right_ids) != 1:
            stats["lanelets_without_bounds"] += 1
            return None
        left = self._way(rel, left_ids[0], ways, stats)
        right = self._way(rel, right_ids[0], ways, stats)
        if left is None or right is None:
            return None
        return left, same_direction(left, right)

    def _rule_polygons(
        self, rule: ExtractRule, ways: dict[int, NDArray[np.float64] | None], stats: dict[str, int]
    ) -> Iterator[Polygon]:
        if rule.extract == "lanelets":
            for rel in self.map.lanelets:
                if not rule.matches(_lanelet_tags(rel.tags)):
                    continue
                bounds = self._bounds_of(rel, ways, stats)
                if bounds is None:
                    continue
                left, right = bounds
                ring = np.concatenate([left, right[::-1]])
                if len(ring) >= 3:
                    yield from self._valid(Polygon(ring), stats)
        else:  # areas
            for rel in self.map.areas:
                if not rule.matches(rel.tags):
                    continue
                outer = [
                    w for wid in rel.members.get("outer", []) if (w := self._way(rel, wid, ways, stats)) is not None
                ]
                inner = [
                    w for wid in rel.members.get("inner", []) if (w := self._way(rel, wid, ways, stats)) is not None
                ]
                shell = _rings(outer)
                if not shell:
                    continue
                holes = _rings(inner)
                geom = shapely.unary_union([Polygon(r) for r in shell])
                if holes:
                    geom = geom.difference(shapely.unary_union([Polygon(r) for r in holes]))
                yield from self._valid(geom, stats)

    @staticmethod
    def _valid(geom: BaseGeometry, stats: dict[str, int]) -> Iterator[Polygon]:
        if not geom.is_valid:
            stats["repaired"] += 1
        yield from polygon_parts(geom)

    def _lines(
        self, ci: int, cls: VectorClass, ways: dict[int, NDArray[np.float64] | None], stats: dict[str, int]
    ) -> Iterator[Feature]:
        done: set[tuple[str, int]] = set()
        for rule in cls.rules:
            if rule.extract == "ways":
                for wid, (_, tags) in self.map.ways.items():
                    xy = ways.get(wid)
                    if xy is None or ("w", wid) in done or not rule.matches(tags):
                        continue
                    done.add(("w", wid))
                    line = LineString(xy)
                    if line.length > 0:
                        yield Feature(ci, line, rule.width_m, f"w{wid}")
            else:  # centrelines
                for rel in self.map.lanelets:
                    if ("r", rel.id) in done or not rule.matches(_lanelet_tags(rel.tags)):
                        continue
                    bounds = self._bounds_of(rel, ways, stats)
                    if bounds is None:
                        continue
                    done.add(("r", rel.id))
                    given = rel.members.get("centerline", [])
                    drawn = self._way(rel, given[0], ways, stats) if len(given) == 1 else None
                    line = LineString(drawn if drawn is not None else centreline(*bounds))
                    if line.length > 0:
                        yield Feature(ci, line, rule.width_m, f"centreline/r{rel.id}")

    def _check_origin(self) -> None:
        if self.origin is None:
            return
        w, s, e, n = self.map.lonlat_bounds()
        x, y = transform_xy(self._fwd, (w + e) / 2, (s + n) / 2)
        if math.hypot(float(x), float(y)) > ORIGIN_FAR_M:
            raise UvilarError(
                f"Lanelet2 map {short(self.path)} lies {math.hypot(float(x), float(y)) / 1e3:.0f} km from the origin "
                f"{self.origin[0]},{self.origin[1]}; give the origin the map was made with (a point near its data)"
            )

    def _origin_for_lanelet2(self) -> tuple[float, float]:
        if self.origin is not None:
            return self.origin
        w, s, e, n = self.map.lonlat_bounds()
        return (s + n) / 2, (w + e) / 2


def _lanelet_tags(tags: Mapping[str, str]) -> Mapping[str, str]:
    """A lanelet's tags with lanelet2's defaults: no subtype is a ``road`` lanelet."""
    return tags if "subtype" in tags else {**tags, "subtype": "road"}


def _rings(parts: list[NDArray[np.float64]]) -> list[NDArray[np.float64]]:
    """Closed rings from area member ways: each closed way is a ring; open ways are joined end to
    end (as OSM multipolygons allow) until they close."""
    rings: list[NDArray[np.float64]] = []
    open_parts: list[NDArray[np.float64]] = []
    for p in parts:
        if len(p) >= 4 and np.allclose(p[0], p[-1]):
            rings.append(p)
        else:
            open_parts.append(p)
    while open_parts:
        cur = open_parts.pop(0)
        grown = True
        while grown and not (len(cur) >= 4 and np.allclose(cur[0], cur[-1])):
            grown = False
            for i, p in enumerate(open_parts):
                for cand in (p, p[::-1]):
                    if np.allclose(cur[-1], cand[0]):
                        cur = np.concatenate([cur, cand[1:]])
                        open_parts.pop(i)
                        grown = True
                        break
                if grown:
                    break
        if len(cur) >= 4 and np.allclose(cur[0], cur[-1]):
            rings.append(cur)
    return rings


def _georef_crs(text: str, path: Path) -> str:
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        crs = CRS.from_user_input(text)
    except CRSError:
        raise UvilarError(
            f"the <geoReference> of Lanelet2 map {short(path)} ({short(text, 80)}) is not a CRS pyproj reads; "
            "pass --source-option origin=LAT,LON instead"
        ) from None
    if not crs.is_projected:
        raise UvilarError(
            f"the <geoReference> of Lanelet2 map {short(path)} is not a projected CRS; "
            "pass --source-option origin=LAT,LON"
        )
    return text


def validate_with_lanelet2(path: Path, origin: tuple[float, float]) -> list[str]:
    """Load the map with the ``lanelet2`` package (UtmProjector at ``origin``) and log its loader's
    errors as warnings; returns them."""
    io = require("lanelet2.io", "lanelet2", "--source-option validate=yes (Lanelet2 map validation)", "lanelet2")
    projection = require("lanelet2.projection", "lanelet2", "--source-option validate=yes", "lanelet2")
    _, errors = io.loadRobust(str(path), projection.UtmProjector(io.Origin(*origin)))
    for e in errors[:20]:
        _log.warning("lanelet2 validation of %s: %s", path, e)
    if len(errors) > 20:
        _log.warning("lanelet2 validation of %s: %d more errors", path, len(errors) - 20)
    return [str(e) for e in errors]


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


def _yes_no(value: str, key: str) -> bool:
    v = value.strip().lower()
    if v in ("yes", "true", "1", "on"):
        return True
    if v in ("no", "false", "0", "off"):
        return False
    raise UvilarError(f"--source-option {key}={short(value)}: give yes or no")


class Lanelet2Plugin:
    """The ``lanelet2`` map source (entry point ``uvilar.map_sources``)."""

    name = "lanelet2"
    summary = "Lanelet2 HD map (.osm with lanelet relations); --source-option origin=LAT,LON or mgrs=GRID"
    suffixes: tuple[str, ...] = ()  # a .osm file is OpenStreetMap unless --source lanelet2 says otherwise
    extra: str | None = None

    def open(
        self,
        path: Path,
        *,
        taxonomy: Path | None,
        crs: str | None,
        bbox_lonlat: tuple[float, float, float, float] | None,
        options: Mapping[str, str],
    ) -> Lanelet2Source:
        opts = check_options(options, OPTIONS, "lanelet2")
        origin = parse_lat_lon(opts["origin"], "--source-option origin") if "origin" in opts else None
        validate = _yes_no(opts["validate"], "validate") if "validate" in opts else False
        tax = VectorTaxonomy.from_file(taxonomy, EXTRACTORS) if taxonomy is not None else None
        return Lanelet2Source(
            Path(path),
            origin=origin,
            crs=crs,
            taxonomy=tax,
            bbox_lonlat=bbox_lonlat,
            validate=validate,
            mgrs=opts.get("mgrs"),
        )


SOURCE = Lanelet2Plugin()
