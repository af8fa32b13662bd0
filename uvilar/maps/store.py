"""The tile store: a zarr v3 group holding one ``C × H × W`` uint8 coverage array.

Layout (format version 1)::

    STORE.zarr/
      zarr.json            group attributes under "uvilar" (see :class:`StoreMetadata`)
      coverage/            uint8 [C, H, W], inner chunks [1, 512, 512] in shards
                           [C, 2048, 2048]; zstd; chunks equal to 0 are never written
      overview/            uint8 [C, H/8, W/8]: the same coverage area-averaged 8×
                           (one [C, 256, 256] chunk per shard), for fast previews

Coverage is multi-hot: channel ``c`` holds 0..255 coverage of class ``c`` (a pixel can be
road and crossing at once). Opening a store, reading its metadata and cropping need no
other file. A store is complete only when its metadata says so; builds write elsewhere
and move the finished store into place (see :mod:`uvilar.maps.build`).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zarr
from numpy.typing import NDArray
from zarr.codecs import ZstdCodec

from uvilar.errors import UvilarError
from uvilar.maps.grid import Grid, crop_affine, crop_size_px
from uvilar.maps.shards import (
    ARRAY_NAME,
    CHUNK_PX,
    OVERVIEW_FACTOR,
    OVERVIEW_NAME,
    SHARD_PX,
    read_chunk_planes,
    reduce_block,
)

FORMAT_VERSION = 1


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
            "source": self.source,
            "builder_version": self.builder_version,
            "build_time": self.build_time,
            "options": self.options,
            "stats": self.stats,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StoreMetadata:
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
        )


def create_coverage_array(group: zarr.Group, num_classes: int, grid: Grid) -> zarr.Array:
    """Create the (empty) coverage array of a new store."""
    return group.create_array(
        ARRAY_NAME,
        shape=(num_classes, grid.height_px, grid.width_px),
        dtype="uint8",
        chunks=(1, CHUNK_PX, CHUNK_PX),
        shards=(num_classes, SHARD_PX, SHARD_PX),
        fill_value=0,
        compressors=ZstdCodec(level=1),
        config={"write_empty_chunks": False},
        dimension_names=("class", "row", "col"),
    )


def create_overview_array(group: zarr.Group, num_classes: int, grid: Grid) -> zarr.Array:
    """Create the 8×-reduced overview array; each shard of coverage owns one chunk of it."""
    f = OVERVIEW_FACTOR
    return group.create_array(
        OVERVIEW_NAME,
        shape=(num_classes, -(-grid.height_px // f), -(-grid.width_px // f)),
        dtype="uint8",
        chunks=(num_classes, SHARD_PX // f, SHARD_PX // f),
        fill_value=0,
        compressors=ZstdCodec(level=1),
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
    if version != FORMAT_VERSION:
        raise UvilarError(
            f"{p} has tile-store format version {version}, this uvilar reads version "
            f"{FORMAT_VERSION}; rebuild it with `uvilar maps build --force`"
        )
    meta = StoreMetadata.from_dict(attrs)
    if not meta.complete:
        raise UvilarError(
            f"{p} is an incomplete tile store (its build did not finish); rerun `uvilar maps build`"
        )
    return meta


class TileStore:
    """A read-only, opened tile store with world↔pixel conversions and rotated crops.

    Decoded ``CHUNK_PX`` squares of all classes are kept in an LRU cache
    (``cache_mb``), so crops along a drive read each chunk once. Thread-safe; safe to
    use from DataLoader workers (each process opens its own handle lazily).
    """

    def __init__(self, path: str | Path, cache_mb: float = 256.0) -> None:
        # a local folder (the default) or an fsspec URL read through zarr
        self.uri = str(path)
        self.local = not is_url(path)
        self.path = Path(path) if self.local else Path(self.uri.split("://", 1)[1])
        self.metadata = read_metadata(path if not self.local else self.path)
        self.grid = self.metadata.grid
        self._cache_mb = cache_mb
        self._array: zarr.Array | None = None
        self._cache: OrderedDict[tuple[int, int], tuple[NDArray[np.uint8], NDArray[np.bool_]]] = OrderedDict()
        self._lock = threading.Lock()
        nbytes = 4 * self.num_groups * CHUNK_PX * CHUNK_PX
        self._cache_capacity = max(4, int(cache_mb * 2**20 // nbytes))

    # --- metadata -------------------------------------------------------------------
    @property
    def num_classes(self) -> int:
        return len(self.metadata.classes)

    @property
    def class_names(self) -> list[str]:
        return self.metadata.class_names

    @property
    def num_groups(self) -> int:
        """Classes are cached four to a group (see ``_chunk``)."""
        return -(-self.num_classes // 4)

    @property
    def crs(self) -> str:
        return self.metadata.crs

    @property
    def resolution_m(self) -> float:
        return self.grid.resolution_m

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
        # picklable for DataLoader workers: drop the open array and the cache
        return {"path": self.path if self.local else self.uri, "cache_mb": self._cache_mb}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"], state["cache_mb"])  # type: ignore[misc]

    def overview(self) -> zarr.Array:
        """The 8×-reduced coverage array (``OVERVIEW_FACTOR``), uint8[C, H/8, W/8]."""
        node = zarr.open_group(self.uri, mode="r")[OVERVIEW_NAME]
        assert isinstance(node, zarr.Array)
        return node

    @property
    def array(self) -> zarr.Array:
        if self._array is None:
            group = zarr.open_group(self.uri, mode="r")
            arr = group[ARRAY_NAME]
            assert isinstance(arr, zarr.Array)
            self._array = arr
        return self._array

    # --- reading --------------------------------------------------------------------
    def _chunk(self, cr: int, cc: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """Chunk square (cr, cc), all classes, as (uint8[G, 512, 512, 4], non-empty[C]).

        Classes are packed four to a group (class k → group k // 4, lane k % 4) so that a
        crop assembles and warps 4-channel images, cv2's fast path, with plain slices.
        """
        key = (cr, cc)
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        entry = self._decode_chunk(cr, cc)
        with self._lock:
            self._cache[key] = entry
            while len(self._cache) > self._cache_capacity:
                self._cache.popitem(last=False)
        return entry

    def _decode_chunk(self, cr: int, cc: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        if self.local:
            planes = read_chunk_planes(self.path / ARRAY_NAME, self.num_classes, cr, cc)
        else:  # any other zarr store: zarr's own reader
            r0, c0 = cr * CHUNK_PX, cc * CHUNK_PX
            data = np.asarray(self.array[:, r0 : r0 + CHUNK_PX, c0 : c0 + CHUNK_PX])
            planes = {}
            for k in np.flatnonzero(data.reshape(self.num_classes, -1).any(axis=1)):
                plane = np.zeros((CHUNK_PX, CHUNK_PX), np.uint8)
                plane[: data.shape[1], : data.shape[2]] = data[k]
                planes[int(k)] = plane
        tile = np.zeros((self.num_groups, CHUNK_PX, CHUNK_PX, 4), np.uint8)
        nonempty = np.zeros(self.num_classes, bool)
        for k, plane in planes.items():
            tile[k // 4, :, :, k % 4] = plane
            nonempty[k] = True
        return tile, nonempty

    def _chunk_range(self, row0: int, col0: int, height: int, width: int) -> list[tuple[int, int, int, int, int, int]]:
        """Chunks under a window, clipped to the store: (cr, cc, a0, a1, b0, b1) in store pixels."""
        g = self.grid
        r_lo, r_hi = max(row0, 0), min(row0 + height, g.height_px)
        c_lo, c_hi = max(col0, 0), min(col0 + width, g.width_px)
        out: list[tuple[int, int, int, int, int, int]] = []
        if r_lo >= r_hi or c_lo >= c_hi:
            return out
        for cr in range(r_lo // CHUNK_PX, (r_hi - 1) // CHUNK_PX + 1):
            for cc in range(c_lo // CHUNK_PX, (c_hi - 1) // CHUNK_PX + 1):
                a0, a1 = max(r_lo, cr * CHUNK_PX), min(r_hi, (cr + 1) * CHUNK_PX)
                b0, b1 = max(c_lo, cc * CHUNK_PX), min(c_hi, (cc + 1) * CHUNK_PX)
                out.append((cr, cc, a0, a1, b0, b1))
        return out

    def _read_group(self, group: int, row0: int, col0: int, height: int, width: int) -> NDArray[np.uint8]:
        """Axis-aligned window of one class group → uint8[H, W, 4]; zeros outside the store."""
        out = np.zeros((height, width, 4), dtype=np.uint8)
        lanes = slice(4 * group, 4 * group + 4)
        for cr, cc, a0, a1, b0, b1 in self._chunk_range(row0, col0, height, width):
            tile, nonempty = self._chunk(cr, cc)
            if not nonempty[lanes].any():
                continue
            tr0, tc0 = cr * CHUNK_PX, cc * CHUNK_PX
            out[a0 - row0 : a1 - row0, b0 - col0 : b1 - col0] = tile[group, a0 - tr0 : a1 - tr0, b0 - tc0 : b1 - tc0]
        return out

    def read_window(self, row0: int, col0: int, height: int, width: int) -> NDArray[np.uint8]:
        """Axis-aligned window → uint8[H, W, C] (channel last); zeros outside the store."""
        groups = [self._read_group(g, row0, col0, height, width) for g in range(self.num_groups)]
        return np.concatenate(groups, axis=2)[..., : self.num_classes]

    def read(self, row0: int, col0: int, height: int, width: int) -> NDArray[np.uint8]:
        """Axis-aligned window → uint8[C, H, W]; zeros outside the store."""
        return np.ascontiguousarray(self.read_window(row0, col0, height, width).transpose(2, 0, 1))

    def crop(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        size_m: float,
        resolution_m: float | None = None,
        channels_last: bool = False,
    ) -> NDArray[np.uint8]:
        """Rotated crop around a pose → uint8[C, S, S] (``S = round(size_m / resolution_m)``).

        The crop is in the frame of the pose (heading-up, pose at the centre; see
        :mod:`uvilar.maps.grid`), bilinear, zero outside the map. ``resolution_m``
        defaults to the store's. Reads only the chunks under the rotated window and warps
        only the classes present there, four at a time (cv2's fast path).
        """
        res = self.resolution_m if resolution_m is None else float(resolution_m)
        size_px = crop_size_px(size_m, res)
        m = crop_affine(self.grid, x_m, y_m, yaw_rad, size_px, res)
        # bounding box of the crop in store pixels (+1 px margin for bilinear)
        corners = np.array([[-0.5, -0.5, 1], [size_px - 0.5, -0.5, 1], [-0.5, size_px - 0.5, 1],
                            [size_px - 0.5, size_px - 0.5, 1]])
        src = corners @ m.T
        c0, r0 = (int(v) for v in np.floor(src.min(axis=0)) - 1)
        c1, r1 = (int(v) for v in np.ceil(src.max(axis=0)) + 2)
        m_local = m.copy()
        m_local[0, 2] -= c0
        m_local[1, 2] -= r0
        present = np.zeros(4 * self.num_groups, bool)
        for cr, cc, *_ in self._chunk_range(r0, c0, r1 - r0, c1 - c0):
            present[: self.num_classes] |= self._chunk(cr, cc)[1]
        c = self.num_classes
        out = np.zeros((size_px, size_px, c) if channels_last else (c, size_px, size_px), np.uint8)
        for g in np.flatnonzero(present.reshape(-1, 4).any(axis=1)):
            k0, k1 = 4 * g, min(4 * g + 4, c)
            warped = _warp(self._read_group(int(g), r0, c0, r1 - r0, c1 - c0), m_local, size_px)
            if channels_last:
                out[..., k0:k1] = warped[..., : k1 - k0]
            else:
                out[k0:k1] = warped[..., : k1 - k0].transpose(2, 0, 1)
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


def _warp(window_hwc: NDArray[np.uint8], m_inverse: NDArray[np.float64], size_px: int) -> NDArray[np.uint8]:
    """Bilinear inverse-mapped warp of an HWC uint8 image of any channel count (cv2 CV_8UC(n))."""
    out = cv2.warpAffine(window_hwc, m_inverse, (size_px, size_px),
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=(0.0, 0.0, 0.0, 0.0))
    return np.asarray(out, dtype=np.uint8).reshape(size_px, size_px, window_hwc.shape[2])


def open_store(path: str | Path, cache_mb: float = 256.0) -> TileStore:
    """Open a complete tile store for reading."""
    return TileStore(path, cache_mb=cache_mb)


def write_metadata(group: zarr.Group, metadata: StoreMetadata) -> None:
    """Write (or replace) the ``uvilar`` attributes of a store group."""
    group.attrs.update({"uvilar": metadata.to_dict()})


def write_store(path: str | Path, coverage: NDArray[np.uint8], metadata: StoreMetadata) -> TileStore:
    """Write a small, in-memory coverage array [C, H, W] as a complete store (tests, fixtures).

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
    arr = create_coverage_array(group, c, g)
    arr[...] = coverage
    f = OVERVIEW_FACTOR
    padded = np.zeros((c, -(-h // f) * f, -(-w // f) * f), np.uint8)
    padded[:, :h, :w] = coverage
    create_overview_array(group, c, g)[...] = reduce_block(padded)
    from dataclasses import replace

    write_metadata(group, replace(metadata, complete=True))
    return TileStore(path)
