"""Argoverse 2 HD maps (``log_map_archive_*.json``) as a tile-store source, per log or per city.

Every Argoverse 2 log ships the vector map around its drive as
``<log>/map/log_map_archive_<log_id>____<CITY>_city_<n>.json``: ``lane_segments`` (left / right
boundaries as ``{x, y, z}`` point lists with ``left_lane_mark_type`` / ``right_lane_mark_type``,
``lane_type``, ``is_intersection``), ``drivable_areas`` (``area_boundary``) and
``pedestrian_crossings`` (``edge1`` / ``edge2``), in the *city frame*: UTM of the city's zone minus
the UTM coordinates of a published origin (av2's ``CITY_ORIGIN_LATLONG_DICT`` / ``UTM_ZONE_MAP``,
copied as :data:`CITY_ORIGINS`). A store built here has that frame as its CRS (:func:`city_crs`),
so AV2 poses need no conversion, and any other store (OSM) is reached through pyproj.

The input is one archive, one log folder, or a folder of logs (a split, or the whole dataset):
the archives of one city are merged into one store (elements that several logs share, by id,
are drawn once). Options: ``city=CODE`` picks a city among several (and names it for an archive
whose file name does not). Classes come from a rule taxonomy (default ``taxonomies/av2-hd.json``,
:class:`uvilar.maps.lanelet2.VectorTaxonomy`).
"""

from __future__ import annotations

import hashlib
import logging
import math
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString, Polygon
from shapely.ops import substring

from uvilar.errors import UvilarError
from uvilar.io import brief, file_sha256, parse_json, read_input_text, short
from uvilar.maps.features import Feature
from uvilar.maps.lanelet2 import (
    BOUNDS_MARGIN_M,
    VectorClass,
    VectorTaxonomy,
    area_features,
    bbox_clip_box,
    centreline,
    check_options,
    polygon_parts,
    same_direction,
    utm_offset_crs,
)
from uvilar.maps.taxonomy import ClassInfo

_log = logging.getLogger(__name__)

# (lat, lon) of each city's origin and its UTM zone (all northern), as published in av2.geometry.utm
CITY_ORIGINS: dict[str, tuple[float, float]] = {
    "ATX": (30.27464237939507, -97.7404457407424),
    "DTW": (42.29993066912924, -83.17555750783717),
    "MIA": (25.77452579915163, -80.19656914449405),
    "PAO": (37.416065, -122.13571963362166),
    "PIT": (40.44177902989321, -80.01294377242584),
    "WDC": (38.889377, -77.0355047439081),
}
UTM_ZONES: dict[str, int] = {"ATX": 14, "DTW": 17, "MIA": 17, "PAO": 10, "PIT": 17, "WDC": 18}
CITY_NAMES = {
    "ATX": "Austin",
    "DTW": "Detroit",
    "MIA": "Miami",
    "PAO": "Palo Alto",
    "PIT": "Pittsburgh",
    "WDC": "Washington, DC",
}
ARCHIVE_GLOB = "log_map_archive_*.json"
_CITY_IN_NAME = re.compile(r"____([A-Z]{3})(?:_city_\d+)?(?:\.json|\.npy)?$")
MAX_ARCHIVES = 10_000  # a folder of more map archives than AV2 has logs is the wrong folder
OUTLINE_PIECE_M = 100.0  # the drivable area's outline is cut into pieces this long (block bucketing)
EXTRACTORS = {
    "drivable_areas": "area",
    "pedestrian_crossings": "area",
    "lane_polygons": "area",
    "lane_marks": "line",
    "lane_centrelines": "line",
    "drivable_outline": "line",
}
OPTIONS = {"city": f"one of {', '.join(CITY_ORIGINS)} (the city to build)"}


def check_city(city: str) -> str:
    """``city`` (upper-cased) if it is an Argoverse 2 city code, else a one-line error."""
    code = city.strip().upper()
    if code not in CITY_ORIGINS:
        raise UvilarError(f"unknown Argoverse 2 city {brief(city)}; the cities are {', '.join(CITY_ORIGINS)}")
    return code


def city_crs(city: str) -> str:
    """PROJ string of an Argoverse 2 city frame (UTM of its zone minus its origin's UTM coordinates)."""
    code = check_city(city)
    return utm_offset_crs(*CITY_ORIGINS[code], zone=UTM_ZONES[code])


def city_of_name(name: str) -> str | None:
    """The city code an AV2 map file's name carries (``…____PIT_city_31785.json``), if any."""
    m = _CITY_IN_NAME.search(name)
    return m.group(1) if m and m.group(1) in CITY_ORIGINS else None


def default_av2_taxonomy() -> VectorTaxonomy:
    """The documented default classes (``av2-hd.json``)."""
    return VectorTaxonomy.packaged("av2-hd", EXTRACTORS)


def find_archives(path: Path) -> list[Path]:
    """The map archives ``path`` names: the file itself, or those of a log folder (``map/``), of a
    folder of logs, or of a folder of splits (``train/<log>/map/``)."""
    if not path.is_dir():
        return [path]  # a file (or a FIFO, a missing path: refused when read)
    found: list[Path] = []
    for pattern in (ARCHIVE_GLOB, f"map/{ARCHIVE_GLOB}", f"*/map/{ARCHIVE_GLOB}", f"*/*/map/{ARCHIVE_GLOB}"):
        found.extend(sorted(path.glob(pattern)))
        if len(found) > MAX_ARCHIVES:
            raise UvilarError(f"{short(path)} holds more than {MAX_ARCHIVES} map archives; pass a split or log folder")
    if not found:
        raise UvilarError(
            f"no Argoverse 2 map archive ({ARCHIVE_GLOB}) in {short(path)} or its <log>/map/ folders; "
            "pass an archive, a log folder or a folder of logs"
        )
    return found


def _points(value: Any, where: str) -> NDArray[np.float64]:
    """An AV2 point list ``[{x, y, z}, …]`` → float64[n, 2]; UvilarError-free: raises ValueError."""
    if not isinstance(value, list) or len(value) < 2:
        raise ValueError(f"{where} is not a list of at least two points")
    xy = np.array([(p["x"], p["y"]) for p in value], dtype=np.float64)
    if not np.all(np.isfinite(xy)):
        raise ValueError(f"{where} has non-finite coordinates")
    return xy


class Av2Archive:
    """One parsed map archive: its elements' geometry (city frame, float64[n, 2]) and tags."""

    def __init__(self, path: Path) -> None:
        self.path = path
        data = parse_json(
            read_input_text(path, "json", "Argoverse 2 map archive"), f"Argoverse 2 map archive {short(path)}"
        )
        if not isinstance(data, Mapping) or not isinstance(data.get("lane_segments"), Mapping):
            raise UvilarError(
                f"{short(path)} is not an Argoverse 2 map archive (no 'lane_segments' object); "
                "pass a log_map_archive_*.json of the AV2 sensor or motion-forecasting dataset"
            )
        self.skipped: list[str] = []
        self.drivable: dict[str, NDArray[np.float64]] = {}
        self.crossings: dict[str, NDArray[np.float64]] = {}
        self.lanes: dict[str, tuple[NDArray[np.float64], NDArray[np.float64], dict[str, str], str, str]] = {}
        for key, da in _entries(data, "drivable_areas", self.skipped):
            try:
                self.drivable[key] = _points(da.get("area_boundary"), f"drivable area {key}")
            except (ValueError, KeyError, TypeError) as e:
                self.skipped.append(str(e))
        for key, pc in _entries(data, "pedestrian_crossings", self.skipped):
            try:
                e1, e2 = (
                    _points(pc.get("edge1"), f"crossing {key} edge1"),
                    _points(pc.get("edge2"), f"crossing {key} edge2"),
                )
                self.crossings[key] = np.array([e1[0], e1[-1], e2[-1], e2[0]])
            except (ValueError, KeyError, TypeError) as e:
                self.skipped.append(str(e))
        for key, ls in _entries(data, "lane_segments", self.skipped):
            try:
                left = _points(ls.get("left_lane_boundary"), f"lane segment {key} left boundary")
                right = _points(ls.get("right_lane_boundary"), f"lane segment {key} right boundary")
                tags = {
                    "lane_type": str(ls.get("lane_type", "")),
                    "is_intersection": str(bool(ls.get("is_intersection"))).lower(),
                }
                self.lanes[key] = (
                    left,
                    right,
                    tags,
                    str(ls.get("left_lane_mark_type", "")),
                    str(ls.get("right_lane_mark_type", "")),
                )
            except (ValueError, KeyError, TypeError) as e:
                self.skipped.append(str(e))


def _entries(data: Mapping[str, Any], layer: str, skipped: list[str]) -> Iterator[tuple[str, Mapping[str, Any]]]:
    records = data.get(layer, {})
    if not isinstance(records, Mapping):
        skipped.append(f"'{layer}' is not an object")
        return
    for key, rec in records.items():
        if isinstance(rec, Mapping):
            yield str(rec.get("id", key)), rec
        else:
            skipped.append(f"{layer} entry {short(key, 40)} is not an object")


class Av2MapSource:
    """A :class:`~uvilar.maps.features.FeatureSource` over the map archives of one Argoverse 2 city.

    ``path``: an archive, a log folder or a folder of logs (:func:`find_archives`); ``city``: the
    city to build (required when the archives span several or their names do not say). Malformed
    elements are skipped with one warning that counts them; an archive that is no AV2 map is refused.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        city: str | None = None,
        taxonomy: VectorTaxonomy | None = None,
        crs: str | None = None,
        bbox_lonlat: tuple[float, float, float, float] | None = None,
    ) -> None:
        self.path = Path(path)
        self.taxonomy = taxonomy or default_av2_taxonomy()
        archives = find_archives(self.path)
        by_city: dict[str | None, list[Path]] = {}
        for a in archives:
            by_city.setdefault(city_of_name(a.name), []).append(a)
        wanted = check_city(city) if city is not None else None
        if wanted is None:
            named = sorted(c for c in by_city if c is not None)
            if len(named) > 1:
                raise UvilarError(
                    f"{short(self.path)} holds map archives of several cities ({', '.join(named)}); "
                    "build one store per city with --source-option city=CODE"
                )
            if not named:
                raise UvilarError(
                    f"cannot tell the city of {short(archives[0])} from its name (…____CITY_city_N.json); "
                    f"pass --source-option city=CODE ({', '.join(CITY_ORIGINS)})"
                )
            wanted = named[0]
        self.city = wanted
        chosen = by_city.get(wanted, []) + (by_city.get(None, []) if city is not None else [])
        if not chosen:
            raise UvilarError(
                f"{short(self.path)} holds no map archive of {wanted}; its cities: {sorted(c for c in by_city if c)}"
            )
        self.archives = [Av2Archive(a) for a in chosen]
        self.log_ids = [a.name[len("log_map_archive_") :].split("____")[0].removesuffix(".json") for a in chosen]
        self._crs = crs or city_crs(wanted)
        self._from_city = None if crs is None else (city_crs(wanted), crs)
        self.clip = bbox_clip_box(self._crs, bbox_lonlat)
        self.bbox_lonlat = bbox_lonlat
        skipped = [s for a in self.archives for s in a.skipped]
        if skipped:
            _log.warning(
                "Argoverse 2 map %s: %d malformed elements skipped (e.g. %s)",
                self.path,
                len(skipped),
                "; ".join(skipped[:3]),
            )
        if not any(a.drivable or a.lanes or a.crossings for a in self.archives):
            raise UvilarError(
                f"the Argoverse 2 map archive(s) in {short(self.path)} hold no usable element; nothing to build"
            )
        self.stats: dict[str, int] = {}
        self._sha256: str | None = None

    def __repr__(self) -> str:
        return f"Av2MapSource({str(self.path)!r}, city={self.city!r}, {len(self.archives)} archives)"

    # --- FeatureSource ----------------------------------------------------------------------------
    @property
    def crs(self) -> str:
        return self._crs

    @property
    def classes(self) -> tuple[ClassInfo, ...]:
        return self.taxonomy.classes

    def bounds(self) -> tuple[float, float, float, float]:
        pts = np.concatenate(
            [
                p
                for a in self.archives
                for p in [
                    *a.drivable.values(),
                    *a.crossings.values(),
                    *(x for lane in a.lanes.values() for x in lane[:2]),
                ]
            ]
        )
        pts = self._to_crs(pts)
        pad = BOUNDS_MARGIN_M + max((r.width_m for c in self.taxonomy.vector_classes for r in c.rules), default=0.0)
        lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def clip_box_m(self) -> tuple[float, float, float, float] | None:
        return self.clip

    def describe(self) -> dict[str, Any]:
        if self._sha256 is None:
            h = hashlib.sha256()
            for a in self.archives:
                h.update(file_sha256(a.path).encode())
            self._sha256 = h.hexdigest()
        lat, lon = CITY_ORIGINS[self.city]
        return {
            "kind": "av2",
            "path": str(self.path.resolve()),
            "sha256": self._sha256,
            "city": self.city,
            "location": self.city,
            "logs": self.log_ids,
            "frame": {
                "city": self.city,
                "origin_lat_deg": lat,
                "origin_lon_deg": lon,
                "utm_zone": UTM_ZONES[self.city],
            },
            "bbox_lonlat": list(self.bbox_lonlat) if self.bbox_lonlat else None,
            "taxonomy": {"name": self.taxonomy.name, "version": self.taxonomy.version},
            "licence": "Argoverse 2: CC BY-NC-SA 4.0",
        }

    def features(self) -> Iterator[Feature]:
        drivable = self._merged("drivable")
        crossings = self._merged("crossings")
        lanes = self._merged_lanes()
        count = 0
        for ci, cls in enumerate(self.taxonomy.vector_classes):
            if cls.kind == "area":
                polys: list[Polygon] = []
                for rule in cls.rules:
                    if rule.extract == "drivable_areas":
                        polys.extend(p for ring in drivable.values() for p in _polygon(ring))
                    elif rule.extract == "pedestrian_crossings":
                        polys.extend(p for ring in crossings.values() for p in _polygon(ring))
                    else:  # lane_polygons
                        for left, right, tags, _, _ in lanes.values():
                            if rule.matches(tags):
                                polys.extend(_polygon(np.concatenate([right, same_direction(right, left)[::-1]])))
                items: Iterator[Feature] = area_features(ci, polys, cls.name)
            else:
                items = self._lines(ci, cls, drivable, lanes)
            for f in items:
                count += 1
                yield f
        self.stats = {"features": count}

    # --- geometry ---------------------------------------------------------------------------------
    def _to_crs(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        if self._from_city is None:
            return xy
        from uvilar.proj import transform_xy, transformer

        x, y = transform_xy(transformer(*self._from_city), xy[:, 0], xy[:, 1])
        return np.stack([x, y], axis=1)

    def _merged(self, layer: str) -> dict[str, NDArray[np.float64]]:
        """A layer over every archive, by element id (an element several logs share is kept once)."""
        out: dict[str, NDArray[np.float64]] = {}
        for a in self.archives:
            for key, ring in getattr(a, layer).items():
                out.setdefault(key, self._to_crs(ring))
        return out

    def _merged_lanes(self) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64], dict[str, str], str, str]]:
        out: dict[str, tuple[NDArray[np.float64], NDArray[np.float64], dict[str, str], str, str]] = {}
        for a in self.archives:
            for key, (left, right, tags, lm, rm) in a.lanes.items():
                if key not in out:
                    out[key] = (self._to_crs(left), self._to_crs(right), tags, lm, rm)
        return out

    def _lines(
        self, ci: int, cls: VectorClass, drivable: Mapping[str, NDArray[np.float64]], lanes: Mapping[str, Any]
    ) -> Iterator[Feature]:
        seen: set[tuple[float, ...]] = set()
        for rule in cls.rules:
            if rule.extract == "lane_marks":
                for key, (left, right, _, left_mark, right_mark) in lanes.items():
                    for side, xy, mark in (("left", left, left_mark), ("right", right, right_mark)):
                        if not rule.matches({"mark_type": mark}):
                            continue
                        sig = _signature(xy)
                        if sig in seen:  # the neighbouring lane segment's boundary: drawn once
                            continue
                        seen.add(sig)
                        yield Feature(ci, LineString(xy), rule.width_m, f"lane/{key}/{side}")
            elif rule.extract == "lane_centrelines":
                for key, (left, right, tags, _, _) in lanes.items():
                    if rule.matches(tags):
                        line = LineString(centreline(right, same_direction(right, left)))
                        if line.length > 0:
                            yield Feature(ci, line, rule.width_m, f"centreline/{key}")
            else:  # drivable_outline
                polys = [p for ring in drivable.values() for p in _polygon(ring)]
                if not polys:
                    continue
                union = shapely.unary_union(polys)
                for k, ring in enumerate(shapely.get_parts(union.boundary)):
                    if not isinstance(ring, LineString) or ring.length == 0:
                        continue
                    n = max(1, math.ceil(ring.length / OUTLINE_PIECE_M))
                    for q in range(n):
                        part = ring if n == 1 else substring(ring, q * ring.length / n, (q + 1) * ring.length / n)
                        if isinstance(part, LineString) and part.length > 0:
                            yield Feature(ci, part, rule.width_m, f"outline/{k}/{q}")


def _polygon(ring: NDArray[np.float64]) -> list[Polygon]:
    return polygon_parts(Polygon(ring)) if len(ring) >= 3 else []


def _signature(xy: NDArray[np.float64]) -> tuple[float, ...]:
    """A lane boundary's identity up to direction (shared boundaries are one line): its rounded points."""
    pts = np.round(xy, 2)
    if tuple(pts[-1]) < tuple(pts[0]):
        pts = pts[::-1]
    return tuple(pts.ravel().tolist())


class Av2MapPlugin:
    """The ``av2`` map source (entry point ``uvilar.map_sources``)."""

    name = "av2"
    summary = "Argoverse 2 HD map archives (log_map_archive_*.json, a log or a folder of logs) in the city frame"
    suffixes: tuple[str, ...] = ()  # a .json file may be anything: --source av2 says it is an AV2 archive
    extra: str | None = None

    def open(
        self,
        path: Path,
        *,
        taxonomy: Path | None,
        crs: str | None,
        bbox_lonlat: tuple[float, float, float, float] | None,
        options: Mapping[str, str],
    ) -> Av2MapSource:
        opts = check_options(options, OPTIONS, "av2")
        tax = VectorTaxonomy.from_file(taxonomy, EXTRACTORS) if taxonomy is not None else None
        return Av2MapSource(Path(path), city=opts.get("city"), taxonomy=tax, crs=crs, bbox_lonlat=bbox_lonlat)


SOURCE = Av2MapPlugin()
