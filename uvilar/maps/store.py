"""The tile store: a zarr v3 group holding a ``C × H × W`` uint8 coverage pyramid.

Layout (format version 2)::

    STORE.zarr/
      zarr.json            group attributes under "uvilar" (see :class:`StoreMetadata`)
      coverage/            uint8 [C, H, W], inner chunks [1, 512, 512] in shards
                           [C, 2048, 2048]; zstd with its frame checksum; shard index
                           crc32c; chunks equal to 0 are never written
      coverage_2x/         the same area-averaged 2× (shards [C, 1024, 1024])
      coverage_4x/         … 4× (shards [C, 512, 512])
      overview/            … 8× (plain chunks [C, 256, 256]), for previews

Every build block (one shard of ``coverage``) owns one shard of each level, written
with it, so levels cost no second pass. Version 1 stores have ``coverage`` and
``overview`` only; they open and crop the same way.

Coverage is multi-hot: channel ``c`` holds 0..255 coverage of class ``c`` (a pixel can be
road and crossing at once). Opening a store, reading its metadata and cropping need no
other file. A store is complete only when its metadata says so; builds write elsewhere
and move the finished store into place (see :mod:`uvilar.maps.build`).
"""

from __future__ import annotations

import json
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from numpy.typing import NDArray
from zarr.codecs import ZstdCodec

from uvilar.errors import UvilarError
from uvilar.maps.grid import Grid, crop_affine, crop_size_px
from uvilar.maps.sampling import (
    LevelTile,
    decode_tile,
    reduce_supersampled,
    sampling_plan,
    warp_group,
    write_group,
)
from uvilar.maps.shards import (
    ARRAY_NAME,
    CHUNK_PX,
    LEVEL_FACTORS,
    OVERVIEW_FACTOR,
    OVERVIEW_NAME,
    SHARD_PX,
    block_pyramid,
    chunk_path,
    fast_layout_problem,
    level_array_name,
    level_shard_px,
    read_planes,
    read_shard_index,
)

__all__ = [
    "ARRAY_NAME", "CHUNK_PX", "FORMAT_VERSION", "OVERVIEW_FACTOR", "OVERVIEW_NAME", "SHARD_PX",
    "ClassInfo", "Level", "StoreMetadata", "TileStore", "open_store", "read_metadata", "write_store",
]

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
V1_LEVELS = (1, OVERVIEW_FACTOR)
V2_LEVELS = (*LEVEL_FACTORS, OVERVIEW_FACTOR)


@dataclass(frozen=True)
class ClassInfo:
    """One channel of the store: its name, geometry kind and the source rules that feed it."""

    name: str
    kind: str  # "area", "line" or "point"
    rules: dict[str, Any] = field(default_factory=dict)
    color: str = "#888888"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "rules": self.rules, "color": self.color}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClassInfo:
        return cls(str(d["name"]), str(d["kind"]), dict(d.get("rules", {})), str(d.get("color", "#888888")))


@dataclass(frozen=True)
class StoreMetadata:
    """Everything needed to use a store; written to the group attributes under ``uvilar``."""

    crs: str  # pyproj-readable (PROJ string or WKT)
    grid: Grid
    classes: tuple[ClassInfo, ...]
    source: dict[str, Any]  # {"kind": "osm"|"nuscenes", "path": ..., "sha256": ..., ...}
    builder_version: str
    build_time: str
    options: dict[str, Any]
    rows: str = "north_to_south"
    format_version: int = FORMAT_VERSION
    complete: bool = False
    stats: dict[str, Any] = field(default_factory=dict)
    levels: tuple[int, ...] = V2_LEVELS  # area-average factors of the arrays, 1 = full resolution

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.classes]

    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": self.format_version,
            "complete": self.complete,
            "crs": self.crs,
            "grid": self.grid.to_dict(),
            "rows": self.rows,
            "pixel_centre_offset": 0.5,
            "classes": [c.to_dict() for c in self.classes],
            "levels": [{"factor": f, "array": level_array_name(f), "resolution_m": self.grid.resolution_m * f}
                       for f in self.levels],
            "source": self.source,
            "builder_version": self.builder_version,
            "build_time": self.build_time,
            "options": self.options,
            "stats": self.stats,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StoreMetadata:
        levels = tuple(int(lv["factor"]) for lv in d["levels"]) if "levels" in d else V1_LEVELS
        return cls(
            crs=str(d["crs"]),
            grid=Grid.from_dict(d["grid"]),
            classes=tuple(ClassInfo.from_dict(c) for c in d["classes"]),
            source=dict(d.get("source", {})),
            builder_version=str(d.get("builder_version", "")),
            build_time=str(d.get("build_time", "")),
            options=dict(d.get("options", {})),
            rows=str(d.get("rows", "north_to_south")),
            format_version=int(d["format_version"]),
            complete=bool(d.get("complete", False)),
            stats=dict(d.get("stats", {})),
            levels=levels,
        )


@dataclass(frozen=True)
class Level:
    """One array of the pyramid: coverage area-averaged ``factor``× on its own pixel grid."""

    factor: int
    array: str
    grid: Grid  # same origin as the store; resolution × factor; size rounded up
    shard_px: int | None  # None: plain chunks (the overview)


def level_grid(grid: Grid, factor: int) -> Grid:
    return Grid(grid.origin_x_m, grid.origin_y_m, grid.resolution_m * factor,
                -(-grid.width_px // factor), -(-grid.height_px // factor))


def create_level_arrays(group: zarr.Group, num_classes: int, grid: Grid,
                        factors: tuple[int, ...] = V2_LEVELS) -> None:
    """Create the (empty) arrays of a new store: sharded levels and the plain 8× overview.

    Shards of every level cover the same world square (one build block), so a block
    writes exactly one shard (or chunk) of each and blocks never share a file.
    """
    for f in factors:
        g = level_grid(grid, f)
        sharded = f != OVERVIEW_FACTOR
        group.create_array(
            level_array_name(f),
            shape=(num_classes, g.height_px, g.width_px),
            dtype="uint8",
            chunks=(1, CHUNK_PX, CHUNK_PX) if sharded else (num_classes, SHARD_PX // f, SHARD_PX // f),
            shards=(num_classes, SHARD_PX // f, SHARD_PX // f) if sharded else None,
            fill_value=0,
            compressors=ZstdCodec(level=1, checksum=True),
            config={"write_empty_chunks": False},
            dimension_names=("class", "row", "col"),
        )


def is_url(path: str | Path) -> bool:
    """True for fsspec URLs (``s3://…``, ``file://…``); local stores are plain paths."""
    return isinstance(path, str) and "://" in path


def read_metadata(path: str | Path) -> StoreMetadata:
    """Read and validate a store's metadata without opening its array (a path or an fsspec URL)."""
    p = path if is_url(path) else Path(path)
    if is_url(path):
        try:
            attrs = zarr.open_group(str(path), mode="r").attrs.asdict().get("uvilar")
        except (FileNotFoundError, KeyError, ValueError) as e:
            raise UvilarError(f"{path} is not a uvilar tile store ({e}); check the URL") from None
        if not isinstance(attrs, dict):
            raise UvilarError(f"{path} is a zarr group but not a uvilar tile store; rebuild it")
    else:
        assert isinstance(p, Path)
        meta_file = p / "zarr.json"
        if not meta_file.is_file():
            raise UvilarError(
                f"{p} is not a uvilar tile store (no zarr.json); build one with `uvilar maps build`"
            )
        try:
            attrs = json.loads(meta_file.read_text())["attributes"]["uvilar"]
        except (KeyError, json.JSONDecodeError) as e:
            raise UvilarError(f"{p} is a zarr group but not a uvilar tile store ({e}); rebuild it") from e
    version = attrs.get("format_version")
    if version not in READABLE_VERSIONS:
        raise UvilarError(
            f"{p} has tile-store format version {version}, this uvilar reads versions "
            f"{' and '.join(map(str, READABLE_VERSIONS))}; rebuild it with `uvilar maps build --force`"
        )
    meta = StoreMetadata.from_dict(attrs)
    if not meta.complete:
        raise UvilarError(
            f"{p} is an incomplete tile store (its build did not finish); rerun `uvilar maps build`"
        )
    return meta


class TileStore:
    """A read-only, opened tile store with world↔pixel conversions and rotated crops.

    Decoded ``CHUNK_PX`` squares of every level (all classes, packed four to a group,
    see :mod:`uvilar.maps.sampling`) are kept in an LRU cache of ``cache_mb``, so crops
    along a drive read each chunk once. Local arrays whose ``zarr.json`` matches the
    layout :mod:`uvilar.maps.shards` decodes are read by it (checking every shard index's
    crc32c); any other array, and any fsspec URL, is read through zarr. Thread-safe;
    safe to use from DataLoader workers (each process opens its own handle lazily).
    """

    def __init__(self, path: str | Path, cache_mb: float = 256.0) -> None:
        # a local folder (the default) or an fsspec URL read through zarr
        self.uri = str(path)
        self.local = not is_url(path)
        self.path = Path(path) if self.local else Path(self.uri.split("://", 1)[1])
        self.metadata = read_metadata(path if not self.local else self.path)
        self.grid = self.metadata.grid
        self.levels: dict[int, Level] = {
            f: Level(f, level_array_name(f), level_grid(self.grid, f),
                     None if f == OVERVIEW_FACTOR else level_shard_px(f))
            for f in self.metadata.levels}
        self._cache_mb = cache_mb
        self._cache_bytes = 0
        self._cache_capacity = max(16 * 2**20, int(cache_mb * 2**20))
        self._cache: OrderedDict[tuple[int, int, int], LevelTile] = OrderedDict()
        self._indexes: OrderedDict[tuple[int, int, int], NDArray[np.uint64] | None] = OrderedDict()
        self._arrays: dict[int, zarr.Array] = {}
        self._readers: dict[int, str | None] = {}
        self._lock = threading.Lock()

    # --- metadata -------------------------------------------------------------------
    @property
    def num_classes(self) -> int:
        return len(self.metadata.classes)

    @property
    def class_names(self) -> list[str]:
        return self.metadata.class_names

    @property
    def num_groups(self) -> int:
        """Classes are cached four to a group (see :mod:`uvilar.maps.sampling`)."""
        return -(-self.num_classes // 4)

    @property
    def crs(self) -> str:
        return self.metadata.crs

    @property
    def resolution_m(self) -> float:
        return self.grid.resolution_m

    @property
    def level_factors(self) -> tuple[int, ...]:
        return tuple(sorted(self.levels))

    def class_index(self, name: str) -> int:
        try:
            return self.class_names.index(name)
        except ValueError:
            raise UvilarError(
                f"class {name!r} is not in store {self.path}; its classes are {self.class_names}"
            ) from None

    def __repr__(self) -> str:
        g = self.grid
        return (
            f"TileStore({self.uri!r}, {self.num_classes} classes, {g.width_px}×{g.height_px} px "
            f"at {g.resolution_m} m/px)"
        )

    def __getstate__(self) -> dict[str, Any]:
        # picklable for DataLoader workers: drop the open arrays and the cache
        return {"path": self.path if self.local else self.uri, "cache_mb": self._cache_mb}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"], state["cache_mb"])  # type: ignore[misc]

    def level_array(self, factor: int) -> zarr.Array:
        """The zarr array of level ``factor`` (1 = full resolution), uint8[C, H/f, W/f]."""
        if factor not in self.levels:
            raise UvilarError(f"store {self.uri} has no level {factor}×; its levels are {self.level_factors}")
        if factor not in self._arrays:
            node = zarr.open_group(self.uri, mode="r")[self.levels[factor].array]
            assert isinstance(node, zarr.Array)
            self._arrays[factor] = node
        return self._arrays[factor]

    def overview(self) -> zarr.Array:
        """The 8×-reduced coverage array (``OVERVIEW_FACTOR``), uint8[C, H/8, W/8]."""
        return self.level_array(OVERVIEW_FACTOR)

    @property
    def array(self) -> zarr.Array:
        return self.level_array(1)

    def reader(self, factor: int) -> str:
        """How level ``factor`` is read: ``"fast"`` (this module's checked decoder) or
        ``"zarr (<why>)"`` (zarr-python's own reader)."""
        problem = self._fast_problem(factor)
        return "fast" if problem is None else f"zarr ({problem})"

    def _fast_problem(self, factor: int) -> str | None:
        if factor not in self._readers:
            level = self.levels[factor]
            if not self.local:
                problem: str | None = "an fsspec URL"
            elif level.shard_px is None:
                problem = "plain chunks"
            else:
                problem = fast_layout_problem(self.path / level.array, self.num_classes, level.shard_px)
            self._readers[factor] = problem
        return self._readers[factor]

    # --- reading --------------------------------------------------------------------
    def _tile(self, factor: int, cr: int, cc: int) -> LevelTile:
        """Chunk square (cr, cc) of a level, all classes, decoded (cached)."""
        key = (factor, cr, cc)
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        tile = decode_tile(self._read_planes(factor, cr, cc), self.num_classes)
        with self._lock:
            if key not in self._cache:
                self._cache[key] = tile
                self._cache_bytes += tile.nbytes
            while self._cache_bytes > self._cache_capacity and len(self._cache) > 1:
                self._cache_bytes -= self._cache.popitem(last=False)[1].nbytes
        return tile

    def _read_planes(self, factor: int, cr: int, cc: int) -> dict[int, NDArray[np.uint8]]:
        level = self.levels[factor]
        if self._fast_problem(factor) is None:
            assert level.shard_px is not None
            n = level.shard_px // CHUNK_PX
            path = chunk_path(self.path, level.array, cr // n, cc // n)
            index = self._shard_index(factor, cr // n, cc // n, path)
            return {} if index is None else read_planes(path, index, cr % n, cc % n)
        r0, c0 = cr * CHUNK_PX, cc * CHUNK_PX
        try:
            data = np.asarray(self.level_array(factor)[:, r0 : r0 + CHUNK_PX, c0 : c0 + CHUNK_PX])
        except UvilarError:
            raise
        except Exception as e:  # zarr's codecs raise their own types (e.g. a crc32c mismatch)
            raise UvilarError(
                f"cannot read chunk ({cr}, {cc}) of {self.uri}/{level.array} through zarr: {e}; "
                "check the store (rebuild it with `uvilar maps build --force` if it is corrupt)") from None
        planes = {}
        for k in np.flatnonzero(data.reshape(self.num_classes, -1).any(axis=1)):
            plane = np.zeros((CHUNK_PX, CHUNK_PX), np.uint8)
            plane[: data.shape[1], : data.shape[2]] = data[k]
            planes[int(k)] = plane
        return planes

    def _shard_index(self, factor: int, sr: int, sc: int, path: Path) -> NDArray[np.uint64] | None:
        key = (factor, sr, sc)
        with self._lock:
            if key in self._indexes:
                return self._indexes[key]
        level = self.levels[factor]
        assert level.shard_px is not None
        index = read_shard_index(path, self.num_classes, level.shard_px)
        with self._lock:
            self._indexes[key] = index
            while len(self._indexes) > 1024:
                self._indexes.popitem(last=False)
        return index

    def _tiles_under(self, factor: int, row0: int, col0: int, height: int,
                     width: int) -> list[tuple[LevelTile, int, int, int, int, int, int]]:
        """Tiles under a level window, clipped to the level: (tile, r, c, a0, a1, b0, b1) with
        (r, c) the tile's first pixel and [a0, a1) × [b0, b1) the overlap, in level pixels."""
        g = self.levels[factor].grid
        r_lo, r_hi = max(row0, 0), min(row0 + height, g.height_px)
        c_lo, c_hi = max(col0, 0), min(col0 + width, g.width_px)
        out: list[tuple[LevelTile, int, int, int, int, int, int]] = []
        if r_lo >= r_hi or c_lo >= c_hi:
            return out
        for cr in range(r_lo // CHUNK_PX, (r_hi - 1) // CHUNK_PX + 1):
            for cc in range(c_lo // CHUNK_PX, (c_hi - 1) // CHUNK_PX + 1):
                r, c = cr * CHUNK_PX, cc * CHUNK_PX
                out.append((self._tile(factor, cr, cc), r, c, max(r_lo, r), min(r_hi, r + CHUNK_PX),
                            max(c_lo, c), min(c_hi, c + CHUNK_PX)))
        return out

    def _group_window(self, tiles: list[tuple[LevelTile, int, int, int, int, int, int]], group: int,
                      row0: int, col0: int, height: int, width: int) -> NDArray[np.uint8]:
        """Axis-aligned window of one class group → uint8[H, W(, lanes)]; zeros outside the store."""
        lanes = min(4, self.num_classes - 4 * group)
        shape = (height, width) if lanes == 1 else (height, width, lanes)
        covered = sum((a1 - a0) * (b1 - b0) for _, _, _, a0, a1, b0, b1 in tiles) == height * width
        out = np.empty(shape, np.uint8) if covered else np.zeros(shape, np.uint8)
        for tile, r, c, a0, a1, b0, b1 in tiles:
            src = tile.groups[group]
            dst = out[a0 - row0 : a1 - row0, b0 - col0 : b1 - col0]
            if src is None:
                if covered:
                    dst[...] = 0
            else:
                dst[...] = src[a0 - r : a1 - r, b0 - c : b1 - c]
        return out

    def read_window(self, row0: int, col0: int, height: int, width: int, factor: int = 1) -> NDArray[np.uint8]:
        """Axis-aligned window of level ``factor`` → uint8[H, W, C] (channel last); zeros outside."""
        if factor not in self.levels:
            raise UvilarError(f"store {self.uri} has no level {factor}×; its levels are {self.level_factors}")
        tiles = self._tiles_under(factor, row0, col0, height, width)
        out = np.zeros((height, width, self.num_classes), np.uint8)
        for g in range(self.num_groups):
            if any(t[0].groups[g] is not None for t in tiles):
                window = self._group_window(tiles, g, row0, col0, height, width)
                out[..., 4 * g : 4 * g + 4] = window.reshape(height, width, -1)
        return out

    def read(self, row0: int, col0: int, height: int, width: int, factor: int = 1) -> NDArray[np.uint8]:
        """Axis-aligned window of level ``factor`` → uint8[C, H, W]; zeros outside the store."""
        return np.ascontiguousarray(self.read_window(row0, col0, height, width, factor).transpose(2, 0, 1))

    def sampling(self, resolution_m: float, supersample: int | None = None) -> tuple[int, int]:
        """(level factor, samples per crop pixel side) a crop at ``resolution_m`` uses; see
        :func:`uvilar.maps.sampling.sampling_plan`."""
        return sampling_plan(self.resolution_m, self.level_factors, resolution_m, supersample)

    def crop(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        size_m: float,
        resolution_m: float | None = None,
        channels_last: bool = False,
        supersample: int | None = None,
    ) -> NDArray[np.uint8]:
        """Rotated crop around a pose → uint8[C, S, S] (``S = round(size_m / resolution_m)``).

        The crop is in the frame of the pose (heading-up, pose at the centre; see
        :mod:`uvilar.maps.grid`), zero outside the map. ``resolution_m`` defaults to the
        store's. Coarser crops are area averages: by default (``supersample=None``) each
        crop pixel is the mean of ``s × s`` bilinear samples of the full-resolution level
        (``s = ceil(resolution_m / store resolution)``), the area average of the store's
        raster over the rotated pixel; ``supersample=k`` instead samples ``k × k`` per pixel
        from the coarsest pyramid level not coarser than ``resolution_m / k`` — faster,
        and blurrier by about one level pixel (``supersample=1``: bilinear in the level
        at the crop's resolution, fastest). Reads only the chunks under the rotated window
        and warps only the class groups present there.
        """
        res = self.resolution_m if resolution_m is None else float(resolution_m)
        size_px = crop_size_px(size_m, res)
        factor, s = self.sampling(res, supersample)
        n = size_px * s
        m = crop_affine(self.levels[factor].grid, x_m, y_m, yaw_rad, n, res / s)
        (a, b, tx), (c, d, ty) = m.tolist()
        # bounding box of the crop in level pixels (+1 px margin for bilinear)
        lo, hi = -0.5, n - 0.5
        us = (a * lo + b * lo, a * hi + b * lo, a * lo + b * hi, a * hi + b * hi)
        vs = (c * lo + d * lo, c * hi + d * lo, c * lo + d * hi, c * hi + d * hi)
        c0, c1 = math.floor(min(us) + tx) - 1, math.ceil(max(us) + tx) + 2
        r0, r1 = math.floor(min(vs) + ty) - 1, math.ceil(max(vs) + ty) + 2
        tiles = self._tiles_under(factor, r0, c0, r1 - r0, c1 - c0)
        k = self.num_classes
        out = np.empty((size_px, size_px, k) if channels_last else (k, size_px, size_px), np.uint8)
        for g in range(self.num_groups):
            if not any(t[0].groups[g] is not None for t in tiles):
                if channels_last:
                    out[..., 4 * g : 4 * g + 4] = 0
                else:
                    out[4 * g : 4 * g + 4] = 0
                continue
            if len(tiles) == 1:  # the window lies in one tile: warp from it, no copy
                tile, r, col = tiles[0][:3]
                src = tile.groups[g]
                assert src is not None
                origin_r, origin_c = r, col
            else:
                src = self._group_window(tiles, g, r0, c0, r1 - r0, c1 - c0)
                origin_r, origin_c = r0, c0
            m_local = np.array([[a, b, tx - origin_c], [c, d, ty - origin_r]])
            warped = reduce_supersampled(warp_group(src, m_local, n), s)
            write_group(out, warped, 4 * g, channels_last)
        return out

    def crop_valid(self, x_m: float, y_m: float, yaw_rad: float, size_m: float,
                   resolution_m: float | None = None) -> NDArray[np.bool_]:
        """bool[S, S]: True where the crop's pixel centres lie inside the store's grid."""
        res = self.resolution_m if resolution_m is None else float(resolution_m)
        size_px = crop_size_px(size_m, res)
        m = crop_affine(self.grid, x_m, y_m, yaw_rad, size_px, res)
        jj, ii = np.meshgrid(np.arange(size_px), np.arange(size_px))
        col = m[0, 0] * jj + m[0, 1] * ii + m[0, 2]
        row = m[1, 0] * jj + m[1, 1] * ii + m[1, 2]
        g = self.grid
        return (col >= -0.5) & (col <= g.width_px - 0.5) & (row >= -0.5) & (row <= g.height_px - 0.5)


def open_store(path: str | Path, cache_mb: float = 256.0) -> TileStore:
    """Open a complete tile store for reading (a local folder or an fsspec URL)."""
    return TileStore(path, cache_mb=cache_mb)


def write_metadata(group: zarr.Group, metadata: StoreMetadata) -> None:
    """Write (or replace) the ``uvilar`` attributes of a store group."""
    group.attrs.update({"uvilar": metadata.to_dict()})


def write_store(path: str | Path, coverage: NDArray[np.uint8], metadata: StoreMetadata) -> TileStore:
    """Write a small, in-memory coverage array [C, H, W] as a complete store (tests, fixtures),
    with all its pyramid levels, through zarr's own writer.

    Large maps are built block by block with :func:`uvilar.maps.build.build_store`.
    """
    if coverage.dtype != np.uint8 or coverage.ndim != 3:
        raise ValueError(f"coverage must be uint8[C, H, W], got {coverage.dtype}{list(coverage.shape)}")
    c, h, w = coverage.shape
    g = metadata.grid
    if (h, w) != (g.height_px, g.width_px) or c != len(metadata.classes):
        raise ValueError(
            f"coverage shape {coverage.shape} does not match grid {g.height_px}×{g.width_px} "
            f"and {len(metadata.classes)} classes"
        )
    group = zarr.open_group(str(path), mode="w")
    create_level_arrays(group, c, g)
    f = OVERVIEW_FACTOR
    padded = np.zeros((c, -(-h // f) * f, -(-w // f) * f), np.uint8)
    padded[:, :h, :w] = coverage
    for factor, level in block_pyramid(padded).items():
        lg = level_grid(g, factor)
        node = group[level_array_name(factor)]
        assert isinstance(node, zarr.Array)
        node[...] = level[:, : lg.height_px, : lg.width_px]
    write_metadata(group, replace(metadata, complete=True, format_version=FORMAT_VERSION, levels=V2_LEVELS))
    return TileStore(path)
