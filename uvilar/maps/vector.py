"""Vector files from a GIS pipeline as a map source: GeoJSON (core), GeoPackage / Shapefile (``vector`` extra).

Classes come from a taxonomy file in the OSM taxonomy's format (:mod:`uvilar.maps.taxonomy`), its
rules matched against each feature's ``properties`` instead of OSM tags; the default is
``osm-navigation`` (an Overpass or ogr2ogr export of OSM data keeps the OSM tags as properties).
A rule ``{"geometry": "area", "tags": {"kind": ["road", "parking"]}}`` puts the polygons whose
``kind`` property is ``road`` or ``parking`` into its class; ``"*"`` matches any value but ``no``.
Property values are compared as text: strings as they are, numbers as JSON writes them (``3``,
``3.5``), booleans as ``true`` / ``false``; null, lists and objects match nothing. Geometry kinds:
(Multi)Polygon → ``area`` rules, (Multi)LineString → ``line``, (Multi)Point → ``point``; the parts of
a GeometryCollection are matched one by one.

Source options (``--source-option KEY=VALUE``):

- ``class-attribute=KEY``: a feature whose property ``KEY`` is a class name goes to that class
  (besides the taxonomy's rules), with the class's kind: a line or point of a class without a
  rule of that geometry is drawn ``width-m`` wide;
- ``width-m=M``: that width (default 1.0 m).
- ``layer=NAME`` (GeoPackage only): the layer to read (default: the first).

CRS: RFC 7946 GeoJSON is WGS84 lon/lat; a legacy ``crs`` member of type ``name``
(``urn:ogc:def:crs:EPSG::25832``, ``EPSG:3857``) is honoured, any other (``link``) is refused.
The store CRS is ``--crs``, else the file's own when it is projected in metres, else a local
transverse Mercator centred on the data (as for OSM). Everything is projected once through
:mod:`uvilar.proj`.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from pyproj import CRS
from pyproj.exceptions import CRSError
from shapely.geometry import shape
from shapely.geometry.base import BaseGeometry

from uvilar.errors import UsageError, UvilarError, require
from uvilar.io import brief, file_sha256, open_input, parse_json, short
from uvilar.maps.features import Feature
from uvilar.maps.projection import Projector
from uvilar.maps.taxonomy import ClassInfo, TagMatcher, Taxonomy, default_osm_taxonomy
from uvilar.proj import transform_xy, transformer

log = logging.getLogger(__name__)

WGS84 = "OGC:CRS84"
# a GeoJSON file is parsed whole: more than this is a job for GeoPackage (read feature by feature)
MAX_GEOJSON_BYTES = 256 << 20
MAX_FEATURES = 5_000_000
DEFAULT_WIDTH_M = 1.0
GEOJSON_OPTIONS = ("class-attribute", "width-m")
OGR_OPTIONS = (*GEOJSON_OPTIONS, "layer")
_KINDS = {
    "Point": "point",
    "MultiPoint": "point",
    "LineString": "line",
    "MultiLineString": "line",
    "Polygon": "area",
    "MultiPolygon": "area",
}


def property_text(value: Any) -> str | None:
    """A property value as the text rules compare with (None: matches nothing)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value
    if isinstance(value, int | float) and math.isfinite(value):
        return json.dumps(value)
    return None


def file_crs(crs_member: Any, where: str) -> str:
    """The CRS of a GeoJSON file from its (legacy) ``crs`` member: WGS84 when absent."""
    if crs_member is None:
        return WGS84
    if not isinstance(crs_member, Mapping) or crs_member.get("type") != "name":
        raise UvilarError(
            f"{where} has a 'crs' member {brief(crs_member, 80)} uvilar cannot follow (only type 'name' is read); "
            "remove it and write WGS84 lon/lat (RFC 7946), or give the CRS as {'type': 'name', 'properties': "
            "{'name': 'EPSG:…'}}"
        )
    props = crs_member.get("properties")
    name = props.get("name") if isinstance(props, Mapping) else None
    if not isinstance(name, str):
        raise UvilarError(f"{where} has a 'crs' member without properties.name; name the CRS (e.g. EPSG:25832)")
    try:
        crs = CRS.from_user_input(name)
    except CRSError:
        raise UvilarError(
            f"{where} names CRS {short(name, 80)}, which pyproj does not know; give an EPSG code"
        ) from None
    if crs.is_geographic:
        if crs.ellipsoid is None or abs(crs.ellipsoid.semi_major_metre - 6378137.0) > 1.0:
            raise UvilarError(f"{where} is in geographic CRS {short(name, 80)}, not WGS84; reproject it to WGS84")
        return WGS84  # GeoJSON coordinates are lon, lat whatever the CRS's axis order says
    return crs.to_string()


def _metric(crs: str) -> bool:
    c = CRS.from_user_input(crs)
    return c.is_projected and {a.unit_name for a in c.axis_info} <= {"metre", "meter"}


def _geometry(raw: Any, where: str) -> BaseGeometry | None:
    """A GeoJSON geometry object → shapely (None for a null geometry); bad ones are one line."""
    if raw is None:
        return None
    if not isinstance(raw, Mapping):
        raise UvilarError(f"{where}: 'geometry' must be a GeoJSON geometry object or null, got {brief(raw, 60)}")
    kind = raw.get("type")
    if kind not in (*_KINDS, "GeometryCollection"):
        raise UvilarError(
            f"{where}: geometry type {brief(kind, 40)} is not a GeoJSON geometry; allowed: "
            f"{', '.join([*_KINDS, 'GeometryCollection'])}"
        )
    try:
        geom = shape(raw)
    except (TypeError, ValueError, KeyError, AttributeError, IndexError, shapely.errors.ShapelyError) as e:
        raise UvilarError(f"{where}: its {kind} has bad coordinates ({short(e, 80)}); fix the file") from None
    coords = shapely.get_coordinates(geom)
    if coords.size and not np.all(np.isfinite(coords)):
        raise UvilarError(f"{where}: its {kind} has coordinates that are not finite numbers; fix the file")
    return geom


def _parts(geom: BaseGeometry) -> Iterator[BaseGeometry]:
    if geom.geom_type == "GeometryCollection":
        for g in shapely.get_parts(geom):
            yield from _parts(g)
    elif not geom.is_empty:
        yield geom


class VectorSource:
    """A :class:`~uvilar.maps.features.FeatureSource` over classified vector records, projected once.

    ``records``: (shapely geometry in ``src_crs``, properties) pairs; ``where``: the file, for
    messages; ``describe``: the source record's extra fields (kind, path …).
    """

    def __init__(
        self,
        records: Iterable[tuple[BaseGeometry | None, Mapping[str, Any]]],
        src_crs: str,
        *,
        path: Path,
        kind: str,
        taxonomy: Taxonomy | None = None,
        crs: str | None = None,
        bbox_lonlat: tuple[float, float, float, float] | None = None,
        options: Mapping[str, str] | None = None,
        accepted: tuple[str, ...] = GEOJSON_OPTIONS,
    ) -> None:
        from uvilar.maps.sources import check_options

        opts = dict(options or {})
        check_options(kind, opts, accepted)
        self.path, self.kind, self.src_crs = path, kind, src_crs
        self.taxonomy = taxonomy or default_osm_taxonomy()
        self.options = opts
        self.class_attribute = opts.get("class-attribute") or None
        self.width_m = _width(opts.get("width-m"))
        self.bbox_lonlat = bbox_lonlat
        feats, seen_keys, unknown = self._classify(records)
        if self.class_attribute is not None and self.class_attribute not in seen_keys:
            keys = ", ".join(sorted(seen_keys)[:12]) or "none"
            raise UvilarError(
                f"no feature of {short(path)} has the property {self.class_attribute!r} named by "
                f"--source-option class-attribute; its properties: {keys}"
            )
        if unknown:
            log.warning(
                "%d features of %s have a %r that is no class of the taxonomy (%s), e.g. %s; they are left out",
                sum(unknown.values()),
                path,
                self.class_attribute,
                ", ".join(self.taxonomy.class_names),
                ", ".join(repr(v) for v, _ in unknown.most_common(3)),
            )
        self._crs = self._store_crs(crs, feats)
        self._features = self._project(feats)
        self._clip = self._clip_box()
        self._sha256: str | None = None

    # --- reading ----------------------------------------------------------------------------
    def _classify(
        self, records: Iterable[tuple[BaseGeometry | None, Mapping[str, Any]]]
    ) -> tuple[list[tuple[int, BaseGeometry, float, str]], set[str], Counter[str]]:
        matchers: dict[str, TagMatcher] = {g: self.taxonomy.matcher(g) for g in ("point", "line", "area")}
        by_name = {c.name: i for i, c in enumerate(self.taxonomy.classes)}
        kinds = [c.kind for c in self.taxonomy.classes]
        out: list[tuple[int, BaseGeometry, float, str]] = []
        seen_keys: set[str] = set()
        unknown: Counter[str] = Counter()
        for n, (geom, props) in enumerate(records):
            if n >= MAX_FEATURES:
                raise UvilarError(
                    f"{short(self.path)} has more than {MAX_FEATURES:,} features; split it, or use a GeoPackage "
                    "per region"
                )
            seen_keys.update(props)
            if geom is None:
                continue
            tags = {str(k): t for k, v in props.items() if (t := property_text(v)) is not None}
            named = tags.get(self.class_attribute) if self.class_attribute else None
            for part in _parts(geom):
                kind = _KINDS[part.geom_type]
                matches = list(matchers[kind](tags))
                if named is not None:
                    ci = by_name.get(named)
                    if ci is None:
                        unknown[named] += 1
                    elif all(c != ci for c, _ in matches):
                        matches.append((ci, 0.0 if kind == "area" or kinds[ci] == "area" else self.width_m))
                for ci, width in matches:
                    out.append((ci, part, width, f"f{n}"))
        return out, seen_keys, unknown

    def _store_crs(self, crs: str | None, feats: list[tuple[int, BaseGeometry, float, str]]) -> str:
        if crs is not None:
            return Projector(crs).crs  # checked: projected, metres
        if self.src_crs != WGS84 and _metric(self.src_crs):
            return self.src_crs
        lonlat = self._lonlat_box(feats)
        if lonlat is None:
            return Projector.for_bounds(0.0, 0.0, 0.0, 0.0).crs  # no feature: refused by the build
        return Projector.for_bounds(*lonlat).crs

    def _lonlat_box(self, feats: list[tuple[int, BaseGeometry, float, str]]) -> tuple[float, ...] | None:
        if self.bbox_lonlat is not None:
            return self.bbox_lonlat
        if not feats:
            return None
        x0, y0, x1, y1 = shapely.total_bounds(np.array([f[1] for f in feats], dtype=object))
        if self.src_crs == WGS84:
            box = (float(x0), float(y0), float(x1), float(y1))
        else:
            lon, lat = transform_xy(transformer(self.src_crs, WGS84), [x0, x1, x0, x1], [y0, y0, y1, y1])
            box = (float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max()))
        if not (-180 <= box[0] <= box[2] <= 180 and -90 <= box[1] <= box[3] <= 90):
            raise UvilarError(
                f"{short(self.path)} has coordinates outside lon/lat range ({box[0]:.6g}, {box[1]:.6g}, "
                f"{box[2]:.6g}, {box[3]:.6g}): RFC 7946 GeoJSON is WGS84 degrees; reproject it or name its CRS"
            )
        return box

    def _project(self, feats: list[tuple[int, BaseGeometry, float, str]]) -> list[Feature]:
        if not feats:
            return []
        geoms = np.array([f[1] for f in feats], dtype=object)
        if self.src_crs != self._crs:
            fwd = transformer(self.src_crs, self._crs)

            def project(xy: NDArray[np.float64]) -> NDArray[np.float64]:
                x, y = transform_xy(fwd, xy[:, 0], xy[:, 1])
                return np.stack([x, y], axis=1)

            geoms = shapely.transform(geoms, project)
        coords = shapely.get_coordinates(geoms)
        if coords.size and not np.all(np.isfinite(coords)):
            raise UvilarError(
                f"{short(self.path)} has features that CRS {short(self._crs, 80)} cannot place; choose a --crs "
                "that covers them"
            )
        return [Feature(ci, g, w, sid) for (ci, _, w, sid), g in zip(feats, geoms, strict=True)]

    def _clip_box(self) -> tuple[float, float, float, float] | None:
        if self.bbox_lonlat is None:
            return None
        w, s, e, n = self.bbox_lonlat
        if not (w < e and s < n and -180 <= w and e <= 180 and -90 <= s and n <= 90):
            raise UsageError(
                f"--bbox {self.bbox_lonlat} is not west,south,east,north in degrees with west < east and south < north"
            )
        lon = np.array([w, e, e, w, (w + e) / 2, (w + e) / 2])
        lat = np.array([s, s, n, n, s, n])
        x, y = transform_xy(transformer(WGS84, self._crs), lon, lat)
        return (float(x.min()), float(y.min()), float(x.max()), float(y.max()))

    # --- the FeatureSource protocol ---------------------------------------------------------
    @property
    def crs(self) -> str:
        return self._crs

    @property
    def classes(self) -> tuple[ClassInfo, ...]:
        return self.taxonomy.classes

    def bounds(self) -> tuple[float, float, float, float]:
        if self._clip is not None:
            return self._clip
        if not self._features:
            return (0.0, 0.0, 0.0, 0.0)
        b = shapely.total_bounds(np.array([f.geometry for f in self._features], dtype=object))
        return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))

    def clip_box_m(self) -> tuple[float, float, float, float] | None:
        return self._clip

    def features(self) -> Iterator[Feature]:
        yield from self._features

    def describe(self) -> dict[str, Any]:
        if self._sha256 is None:
            self._sha256 = file_sha256(self.path)
        return {
            "kind": self.kind,
            "path": str(self.path.resolve()),
            "sha256": self._sha256,
            "bytes": self.path.stat().st_size,
            "file_crs": self.src_crs,
            "bbox_lonlat": list(self.bbox_lonlat) if self.bbox_lonlat else None,
            "options": dict(sorted(self.options.items())),
            "taxonomy": self.taxonomy.source,
        }


def _width(text: str | None) -> float:
    if text is None:
        return DEFAULT_WIDTH_M
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0 < value <= 200):
        raise UsageError(f"--source-option width-m={short(text, 40)} must be a width in metres, > 0 and ≤ 200")
    return value


def read_geojson(path: Path) -> tuple[list[tuple[BaseGeometry | None, Mapping[str, Any]]], str]:
    """The (geometry, properties) records and CRS of a GeoJSON file (a FeatureCollection, a Feature or
    a bare geometry), read through :mod:`uvilar.io` (a regular file, at most ``MAX_GEOJSON_BYTES``)."""
    where = f"GeoJSON file {short(path)}"
    with open_input(path, "table", "GeoJSON file") as f:
        size = os.fstat(f.fileno()).st_size
        if size > MAX_GEOJSON_BYTES:
            raise UvilarError(
                f"{where} is {size / 2**20:.0f} MiB, more than the {MAX_GEOJSON_BYTES >> 20} MiB a GeoJSON file may "
                "have (it is parsed whole); convert it to a GeoPackage (ogr2ogr out.gpkg in.geojson)"
            )
        data = f.read()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise UvilarError(
            f"{where} is not UTF-8 text (byte {e.start}); RFC 7946 GeoJSON is UTF-8: export it again"
        ) from None
    doc = parse_json(text, where, "fix the file or export it again")
    if not isinstance(doc, Mapping) or not isinstance(doc.get("type"), str):
        raise UvilarError(f"{where} is JSON but no GeoJSON object (no 'type'); export a FeatureCollection")
    src_crs = file_crs(doc.get("crs"), where)
    kind = doc["type"]
    if kind == "FeatureCollection":
        feats = doc.get("features")
        if not isinstance(feats, list):
            raise UvilarError(f"{where}: its FeatureCollection has no 'features' list; fix the file")
    elif kind == "Feature":
        feats = [doc]
    else:  # a bare geometry: no properties, so only class-attribute-less rules … none match
        feats = [{"type": "Feature", "geometry": doc, "properties": {}}]
    records: list[tuple[BaseGeometry | None, Mapping[str, Any]]] = []
    for i, feat in enumerate(feats):
        at = f"{where} feature #{i}"
        if not isinstance(feat, Mapping) or feat.get("type") != "Feature":
            raise UvilarError(f"{at} is not a GeoJSON Feature (type 'Feature'); got {brief(feat, 60)}")
        props = feat.get("properties")
        if props is None:
            props = {}
        if not isinstance(props, Mapping):
            raise UvilarError(f"{at}: 'properties' must be an object or null, got {brief(props, 60)}")
        records.append((_geometry(feat.get("geometry"), at), props))
    return records, src_crs


def read_ogr(path: Path, layer: str | None) -> tuple[list[tuple[BaseGeometry | None, Mapping[str, Any]]], str]:
    """The records and CRS of a GeoPackage / Shapefile layer, read with pyogrio (the ``vector`` extra)."""
    pyogrio = require("pyogrio", "vector", "GeoPackage / Shapefile map sources")
    with open_input(path, "table", "vector file"):
        pass  # a regular file of a bounded size: checked before GDAL opens it
    try:
        meta, _, wkb, fields = pyogrio.raw.read(str(path), layer=layer)
    except Exception as e:  # pyogrio's DataSourceError, DataLayerError, … (GDAL's text)
        raise UvilarError(
            f"cannot read vector file {short(path)}: {short(e, 160)}; check the file and --source-option layer"
        ) from None
    crs_text = meta.get("crs")
    src_crs = WGS84 if not crs_text else file_crs({"type": "name", "properties": {"name": crs_text}}, str(path))
    names = list(meta.get("fields", []))
    geoms = shapely.from_wkb(np.asarray(wkb, dtype=object)) if wkb is not None else []
    records: list[tuple[BaseGeometry | None, Mapping[str, Any]]] = []
    for i, g in enumerate(geoms):
        props = {
            n: (col[i].item() if hasattr(col[i], "item") else col[i]) for n, col in zip(names, fields, strict=True)
        }
        records.append((None if g is None or g.is_empty else g, props))
    return records, src_crs


class GeoJsonPlugin:
    """``--source geojson``: an RFC 7946 GeoJSON file (see the module docstring)."""

    name = "geojson"
    summary = "GeoJSON vector file; classes from the taxonomy's rules on feature properties (option class-attribute)"
    suffixes = (".geojson", ".geo.json")
    extra: str | None = None

    def open(
        self,
        path: Path,
        *,
        taxonomy: Path | None,
        crs: str | None,
        bbox_lonlat: tuple[float, float, float, float] | None,
        options: Mapping[str, str],
    ) -> VectorSource:
        """A :class:`VectorSource` over the GeoJSON file ``path``."""
        from uvilar.maps.sources import check_options

        check_options(self.name, options, GEOJSON_OPTIONS)  # before the file is read
        tax = Taxonomy.from_file(taxonomy) if taxonomy else None
        records, src_crs = read_geojson(path)
        return VectorSource(
            records, src_crs, path=path, kind=self.name, taxonomy=tax, crs=crs, bbox_lonlat=bbox_lonlat, options=options
        )


class OgrPlugin:
    """``--source ogr``: a GeoPackage or Shapefile read with pyogrio (``pip install 'uvilar[vector]'``)."""

    name = "ogr"
    summary = "GeoPackage / Shapefile through pyogrio (GDAL); same classes as geojson, option layer"
    suffixes = (".gpkg", ".shp")
    extra: str | None = "vector"

    def open(
        self,
        path: Path,
        *,
        taxonomy: Path | None,
        crs: str | None,
        bbox_lonlat: tuple[float, float, float, float] | None,
        options: Mapping[str, str],
    ) -> VectorSource:
        """A :class:`VectorSource` over one layer of ``path``."""
        from uvilar.maps.sources import check_options

        check_options(self.name, options, OGR_OPTIONS)
        tax = Taxonomy.from_file(taxonomy) if taxonomy else None
        records, src_crs = read_ogr(path, options.get("layer") or None)
        rest = {k: v for k, v in options.items() if k != "layer"}
        return VectorSource(
            records, src_crs, path=path, kind=self.name, taxonomy=tax, crs=crs, bbox_lonlat=bbox_lonlat, options=rest
        )


GEOJSON = GeoJsonPlugin()
OGR = OgrPlugin()
