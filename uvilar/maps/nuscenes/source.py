"""nuScenes HD maps as a :class:`~uvilar.maps.features.FeatureSource` for the tile-store build.

Records are streamed layer by layer through the real devkit's record and geometry
accessors (``NuScenesMap.<layer>`` records, ``extract_polygon``, ``extract_line``,
``discretize_lanes``), not through ``get_map_mask`` / ``get_records_in_patch``, which
with Shapely 2 crash on dividers clipped into several pieces and miss lines that cross
a patch without a vertex inside it. Every record is yielded whole, in the map frame
(x east, y north, metres); the shared build clips and rasterizes.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.ops import substring

from uvilar.config import parse_config
from uvilar.errors import UvilarError
from uvilar.io import file_sha256
from uvilar.maps.features import Feature
from uvilar.maps.nuscenes.crs import MapFrame
from uvilar.maps.nuscenes.devkit import check_files, expansion_path, load_map, resolve_map_names
from uvilar.maps.nuscenes.taxonomy import HDClass, HDTaxonomy, default_hd_taxonomy
from uvilar.maps.taxonomy import ClassInfo

if TYPE_CHECKING:
    from nuscenes.map_expansion.map_api import NuScenesMap

_log = logging.getLogger(__name__)
_CENTRELINE_BATCH = 256  # lanes per discretize_lanes call: bounded memory on 100k-lane maps


@dataclass(frozen=True)
class NuScenesSourceConfig:
    """Options of the nuScenes source (the classes themselves live in the taxonomy).

    outline_piece_m: road-boundary rings are cut into pieces of at most this length, so
        that the block-wise build buckets a ring into the blocks it touches only.
    bounds_margin_m: margin around the map's nodes in :meth:`NuScenesMapSource.bounds`.
    centreline_simplify_m: discretized centrelines are simplified (Douglas–Peucker) within
        this distance: straight lanes keep 2 points instead of one every 0.25 m, and the
        anti-aliased strokes of many tiny segments do not pile up into a fatter line.
    """

    outline_piece_m: float = 100.0
    bounds_margin_m: float = 2.0
    centreline_simplify_m: float = 0.01

    def __post_init__(self) -> None:
        if not self.outline_piece_m > 0:
            raise UvilarError(f"outline_piece_m must be > 0 metres, got {self.outline_piece_m}")
        if not self.bounds_margin_m >= 0:
            raise UvilarError(f"bounds_margin_m must be >= 0 metres, got {self.bounds_margin_m}")
        if not self.centreline_simplify_m >= 0:
            raise UvilarError(f"centreline_simplify_m must be >= 0 metres, got {self.centreline_simplify_m}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> NuScenesSourceConfig:
        return parse_config(cls, d, "nuScenes source", "option")


class NuScenesMapSource:
    """One nuScenes map (``DATAROOT/maps/expansion/<map_name>.json``) as store features.

    ``crs`` is the map frame (:func:`uvilar.maps.nuscenes.crs.map_crs`); ``classes``
    come from the taxonomy (default ``nuscenes-hd``). Empty layers are logged as
    warnings (their channel stays zero); a map without any feature raises UvilarError.
    Features stream record by record, except ``outline`` classes, which need the union of
    their layers' polygons (that layer's geometry, while the devkit holds the whole file).
    """

    def __init__(
        self,
        dataroot: str | Path,
        map_name: str,
        taxonomy: HDTaxonomy | None = None,
        config: NuScenesSourceConfig | None = None,
    ) -> None:
        self.dataroot = Path(dataroot)
        self.map_name = map_name
        self.taxonomy = taxonomy or default_hd_taxonomy()
        self.config = config or NuScenesSourceConfig()
        self.path = expansion_path(dataroot, map_name)
        self.map: NuScenesMap = load_map(dataroot, map_name)
        self.frame = MapFrame(map_name)
        self.stats: dict[str, int] = {}
        self._sha256: str | None = None
        self._check_layers()

    def __repr__(self) -> str:
        return f"NuScenesMapSource({str(self.dataroot)!r}, {self.map_name!r}, {len(self.taxonomy.hd_classes)} classes)"

    # --- FeatureSource --------------------------------------------------------------------
    @property
    def crs(self) -> str:
        return self.frame.crs

    @property
    def classes(self) -> tuple[ClassInfo, ...]:
        return self.taxonomy.classes

    def bounds(self) -> tuple[float, float, float, float]:
        """(min_x, min_y, max_x, max_y) of all nodes, plus the widest line and a margin, metres."""
        nodes = self.map.node
        xy = np.array([(n["x"], n["y"]) for n in nodes], dtype=np.float64).reshape(-1, 2)
        pad = self.config.bounds_margin_m + max((c.width_m for c in self.taxonomy.hd_classes), default=0.0)
        lo, hi = xy.min(axis=0) - pad, xy.max(axis=0) + pad
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def clip_box_m(self) -> None:
        """None: a nuScenes map is whole (no feature reaches past it), so its store is not cut."""
        return None

    def features(self) -> Iterator[Feature]:
        """Stream every class's features; counts land in :attr:`stats` when done."""
        stats = {"features": 0, "repaired_polygons": 0, "skipped_records": 0, "lanes_without_path": 0}
        for ci, cls in enumerate(self.taxonomy.hd_classes):
            if cls.extract == "polygons":
                it = self._polygons(ci, cls, stats)
            elif cls.extract == "lines":
                it = self._lines(ci, cls, stats)
            elif cls.extract == "centrelines":
                it = self._centrelines(ci, cls, stats)
            else:
                it = self._outline(ci, cls, stats)
            for f in it:
                stats["features"] += 1
                yield f
        self.stats = stats
        if stats["skipped_records"] or stats["repaired_polygons"] or stats["lanes_without_path"]:
            _log.warning(
                "nuScenes map %s: %d records without usable geometry skipped, %d invalid polygons "
                "repaired, %d lanes without an arcline path",
                self.map_name,
                stats["skipped_records"],
                stats["repaired_polygons"],
                stats["lanes_without_path"],
            )

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "nuscenes",
            "path": str(self.path),
            "sha256": self.sha256,
            "map_name": self.map_name,
            "expansion_version": str(self.map.version),
            "reader": f"nuscenes-devkit {_devkit_version()}",
            "frame": self.frame.to_dict(),
            "taxonomy": {"name": self.taxonomy.name, "version": self.taxonomy.version},
            "options": {
                "outline_piece_m": self.config.outline_piece_m,
                "centreline_simplify_m": self.config.centreline_simplify_m,
            },
        }

    @property
    def sha256(self) -> str:
        if self._sha256 is None:
            self._sha256 = file_sha256(self.path)
        return self._sha256

    # --- geometry through the devkit ---------------------------------------------------------
    def polygon(self, polygon_token: str, stats: dict[str, int] | None = None) -> Polygon | MultiPolygon | None:
        """``extract_polygon`` of one polygon record, repaired if invalid; None if unusable."""
        try:
            poly = self.map.extract_polygon(polygon_token)
        except (ValueError, shapely.errors.GEOSException):
            # fewer than 3 distinct nodes: the devkit cannot build a ring
            if stats is not None:
                stats["skipped_records"] += 1
            return None
        if poly.is_empty:
            return None
        if poly.is_valid:
            return poly
        if stats is not None:
            stats["repaired_polygons"] += 1
        parts = [g for g in _flatten(shapely.make_valid(poly)) if isinstance(g, Polygon) and not g.is_empty]
        if not parts:
            return None
        return parts[0] if len(parts) == 1 else MultiPolygon(parts)

    def line(self, line_token: str, stats: dict[str, int] | None = None) -> LineString | None:
        """``extract_line`` of one line record; None for lines of fewer than two nodes."""
        try:
            line = self.map.extract_line(line_token)
        except (ValueError, shapely.errors.GEOSException):
            if stats is not None:
                stats["skipped_records"] += 1
            return None
        return None if line.is_empty or line.length == 0 else line

    def polygon_tokens(self, layer: str, stats: dict[str, int] | None = None) -> Iterator[tuple[str, str]]:
        """(record token, polygon token) of every polygon of a layer (drivable areas have several)."""
        for record in getattr(self.map, layer):
            tokens = record.get("polygon_tokens", []) if layer == "drivable_area" else [record.get("polygon_token")]
            for token in tokens:
                if token:
                    yield record["token"], token
                elif stats is not None:
                    stats["skipped_records"] += 1

    # --- extractors ---------------------------------------------------------------------------
    def _polygons(self, ci: int, cls: HDClass, stats: dict[str, int]) -> Iterator[Feature]:
        for layer in cls.layers:
            for record_token, polygon_token in self.polygon_tokens(layer, stats):
                poly = self.polygon(polygon_token, stats)
                if poly is not None:
                    yield Feature(ci, poly, 0.0, f"{layer}/{record_token}")

    def _lines(self, ci: int, cls: HDClass, stats: dict[str, int]) -> Iterator[Feature]:
        for layer in cls.layers:
            for record in getattr(self.map, layer):
                token = record.get("line_token")
                if not token:
                    stats["skipped_records"] += 1
                    continue
                line = self.line(token, stats)
                if line is not None:
                    yield Feature(ci, line, cls.width_m, f"{layer}/{record['token']}")

    def _centrelines(self, ci: int, cls: HDClass, stats: dict[str, int]) -> Iterator[Feature]:
        tokens = [r["token"] for layer in cls.layers for r in getattr(self.map, layer)]
        for start in range(0, len(tokens), _CENTRELINE_BATCH):
            batch = tokens[start : start + _CENTRELINE_BATCH]
            for token, poses in self.map.discretize_lanes(batch, cls.discretization_m).items():
                line = _polyline(poses)
                if line is None:
                    stats["lanes_without_path"] += 1
                    continue
                if self.config.centreline_simplify_m > 0:
                    line = line.simplify(self.config.centreline_simplify_m, preserve_topology=False)
                yield Feature(ci, line, cls.width_m, f"centreline/{token}")

    def _outline(self, ci: int, cls: HDClass, stats: dict[str, int]) -> Iterator[Feature]:
        polys = [
            p
            for layer in cls.layers
            for _, t in self.polygon_tokens(layer, stats)
            if (p := self.polygon(t, stats)) is not None
        ]
        if not polys:
            return
        union = shapely.unary_union(polys)
        piece = self.config.outline_piece_m
        for k, ring in enumerate(_flatten(union.boundary)):
            if not isinstance(ring, LineString) or ring.length == 0:
                continue
            n = max(1, int(np.ceil(ring.length / piece)))
            for q in range(n):
                part = ring if n == 1 else substring(ring, q * ring.length / n, (q + 1) * ring.length / n)
                if isinstance(part, LineString) and part.length > 0:
                    yield Feature(ci, part, cls.width_m, f"outline/{k}/{q}")

    def _check_layers(self) -> None:
        empty = []
        for cls in self.taxonomy.hd_classes:
            if not any(len(getattr(self.map, layer)) for layer in cls.layers):
                empty.append(cls.name)
                _log.warning(
                    "nuScenes map %s: layer(s) %s are empty; channel %r will be all zero",
                    self.map_name,
                    "/".join(cls.layers),
                    cls.name,
                )
        if len(empty) == len(self.taxonomy.hd_classes):
            raise UvilarError(
                f"{self.path} has no records in any layer the taxonomy reads "
                f"({sorted({x for c in self.taxonomy.hd_classes for x in c.layers})}); "
                "there is nothing to build"
            )
        if not self.map.node:
            raise UvilarError(f"{self.path} has no nodes; there is nothing to build")


def _polyline(poses: list[tuple[float, float, float]]) -> LineString | None:
    """Discretized (x, y, yaw) poses → LineString without repeated points (paths share ends)."""
    if len(poses) < 2:
        return None
    xy = np.asarray(poses, dtype=np.float64)[:, :2]
    keep = np.ones(len(xy), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(xy, axis=0)) > 1e-9, axis=1)
    xy = xy[keep]
    return LineString(xy) if len(xy) >= 2 else None


def _flatten(geom: BaseGeometry) -> Iterator[BaseGeometry]:
    if hasattr(geom, "geoms"):
        for g in geom.geoms:
            yield from _flatten(g)
    else:
        yield geom


def _devkit_version() -> str:
    try:
        return metadata.version("nuscenes-devkit")
    except metadata.PackageNotFoundError:
        return "unknown"


def nuscenes_sources(
    dataroot: str | Path, map_name: str, taxonomy: HDTaxonomy | None = None, config: NuScenesSourceConfig | None = None
) -> list[NuScenesMapSource]:
    """Sources for one map or, with ``map_name='all'``, the four maps (checked before any load)."""
    names = resolve_map_names(map_name)
    check_files(dataroot, names)
    return [NuScenesMapSource(dataroot, n, taxonomy, config) for n in names]


class NuScenesPlugin:
    """``--source nuscenes DATAROOT --source-option map=NAME``: one map of the nuScenes map expansion.

    The same build as ``maps build --nuscenes DATAROOT --map NAME`` (which also takes ``all``).
    """

    name = "nuscenes"
    summary = "nuScenes map expansion v1.3 (INPUT: the dataroot; --source-option map=NAME)"
    suffixes: tuple[str, ...] = ()  # a folder: never detected by its name
    extra: str | None = "nuscenes"
    OPTIONS = ("map",)

    def open(
        self,
        path: Path,
        *,
        taxonomy: Path | None,
        crs: str | None,
        bbox_lonlat: tuple[float, float, float, float] | None,
        options: Mapping[str, str],
    ) -> NuScenesMapSource:
        """The :class:`NuScenesMapSource` of map ``options['map']`` under the dataroot ``path``."""
        from uvilar.errors import UsageError
        from uvilar.maps.nuscenes.crs import MAP_NAMES
        from uvilar.maps.nuscenes.devkit import devkit
        from uvilar.maps.sources import check_options

        check_options(self.name, options, self.OPTIONS)
        name = options.get("map")
        if name not in MAP_NAMES:
            raise UsageError(
                f"--source nuscenes needs --source-option map=NAME with NAME one of {', '.join(MAP_NAMES)} "
                f"(got {name!r}; for all four maps use --nuscenes DATAROOT --map all)"
            )
        for flag, value in (("--crs", crs), ("--bbox", bbox_lonlat)):
            if value:
                raise UsageError(f"{flag} applies to OSM sources; nuScenes stores use the map's own frame")
        devkit("nuscenes.map_expansion.map_api")  # a missing extra is said before any file is looked at
        check_files(path, [name])
        return NuScenesMapSource(path, name, HDTaxonomy.from_file(taxonomy) if taxonomy else None)


SOURCE = NuScenesPlugin()
