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

A corridor build (``maps build --around``) records the blocks it built as ``stats["coverage_blocks"]``
(store block rows, cols; one block = one shard of ``coverage``): :attr:`TileStore.coverage`. A crop that
reaches outside them is refused and :meth:`TileStore.crop_valid` marks their pixels invalid, so that a
map never reads as empty where it was not built. Stores without the list cover their whole grid.

Coverage is multi-hot: channel ``c`` holds 0..255 coverage of class ``c`` (a pixel can be
road and crossing at once). Opening a store, reading its metadata and cropping need no
other file. A store is complete only when its metadata says so; builds write elsewhere
and move the finished store into place (see :mod:`uvilar.maps.build`).
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from numpy.typing import NDArray

from uvilar.errors import UvilarError
from uvilar.io import read_input_text
from uvilar.maps.grid import crop_affine, crop_size_px
from uvilar.maps.metadata import (
    FORMAT_VERSION,
    V2_LEVELS,
    Level,
    StoreMetadata,
    check_remote_allowed,
    create_level_arrays,
    is_url,
    level_grid,
    read_metadata,
    write_metadata,
)
from uvilar.maps.sampling import (
    LevelTile,
    box_filter,
    class_groups,
    decode_tile,
    reduce_supersampled,
    sampling_plan,
    warp_group,
    write_group,
)
from uvilar.maps.shards import (
    ARRAY_NAME,
    CHUNK_PX,
    OVERVIEW_FACTOR,
    OVERVIEW_NAME,
    SHARD_PX,
    block_pyramid,
    chunk_path,
    fast_layout_problem,
    level_array_name,
    level_shard_px,
    missing_shard,
    not_regular_shard,
    read_planes,
    read_shard_index,
)

__all__ = [  # metadata names are re-exported: callers import them from here
    "ARRAY_NAME",
    "CHUNK_PX",
    "FORMAT_VERSION",
    "OVERVIEW_FACTOR",
    "OVERVIEW_NAME",
    "SHARD_PX",
    "Level",
    "StoreMetadata",
    "TileStore",
    "check_remote_allowed",
    "create_level_arrays",
    "is_url",
    "open_store",
    "read_metadata",
    "write_metadata",
    "write_store",
]

# kept crop windows extend this far (level pixels, within decoded tiles) beyond the crop's
_WINDOW_MARGIN_PX = 48


class TileStore:
    """A read-only, opened tile store with world↔pixel conversions and rotated crops.

    Decoded ``CHUNK_PX`` squares of every level (all classes, packed four to a group,
    see :mod:`uvilar.maps.sampling`) are kept in an LRU cache of ``cache_mb``, so crops
    along a drive read each chunk once. Local arrays whose ``zarr.json`` matches the
    layout :mod:`uvilar.maps.shards` decodes are read by it (checking every shard index's
    crc32c); any other array, and any fsspec URL, is read through zarr. Thread-safe;
    safe to use from DataLoader workers (each process opens its own handle lazily).
    """

    def __init__(self, path: str | Path, cache_mb: float = 256.0, *, allow_remote: bool = False) -> None:
        # a local folder (the default) or, where remote stores are allowed, an fsspec URL read through zarr
        self.uri = str(path)
        self.local = not is_url(path)
        self.allow_remote = allow_remote
        self.path = Path(path) if self.local else Path(self.uri.split("://", 1)[1])
        self.metadata = read_metadata(path if not self.local else self.path, allow_remote=allow_remote)
        self.grid = self.metadata.grid
        self.levels: dict[int, Level] = {
            f: Level(
                f, level_array_name(f), level_grid(self.grid, f), None if f == OVERVIEW_FACTOR else level_shard_px(f)
            )
            for f in self.metadata.levels
        }
        pixels = self.metadata.stats.get("pixels_per_class", {})
        self.groups = class_groups(
            self.num_classes, [pixels.get(n, 0) for n in self.class_names] if isinstance(pixels, dict) else None
        )
        # (row, col) of every build block written (format 2 since this list): a listed shard
        # that is missing is an error, an unlisted one is empty map; None: not recorded
        shards = self.metadata.stats.get("shards")
        self._written: frozenset[tuple[int, int]] | None = (
            frozenset((int(r), int(c)) for r, c in shards) if isinstance(shards, list) else None
        )
        # the blocks a corridor build built (store block row, col); None: the whole grid
        cover = self.metadata.stats.get("coverage_blocks")
        self.coverage: frozenset[tuple[int, int]] | None = (
            frozenset((int(r), int(c)) for r, c in cover) if isinstance(cover, list) else None
        )
        self._cache_mb = cache_mb
        self._cache_bytes = 0
        self._cache_capacity = max(16 * 2**20, int(cache_mb * 2**20))
        self._cache: OrderedDict[tuple[int, int, int], LevelTile] = OrderedDict()
        self._indexes: OrderedDict[tuple[int, int, int], NDArray[np.uint64] | None] = OrderedDict()
        self._arrays: dict[int, zarr.Array[Any]] = {}
        self._readers: dict[int, str | None] = {}
        self._block_keyed: dict[int, bool] = {}
        # the last assembled crop window per (level, group, box size): (its valid region
        # r0, c0, r1, c1; the image; the level pixel of its (0, 0); how often it was reused)
        self._windows: dict[
            tuple[int, int, int], tuple[tuple[int, int, int, int], NDArray[np.uint8], int, int, int]
        ] = {}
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
        """Classes are cached four to a group (``groups``; see :mod:`uvilar.maps.sampling`)."""
        return len(self.groups)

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
        return {
            "path": self.path if self.local else self.uri,
            "cache_mb": self._cache_mb,
            "allow_remote": self.allow_remote,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"], state["cache_mb"], allow_remote=state.get("allow_remote", False))  # type: ignore[misc]

    def level_array(self, factor: int) -> zarr.Array[Any]:
        """The zarr array of level ``factor`` (1 = full resolution), uint8[C, H/f, W/f]."""
        if factor not in self.levels:
            raise UvilarError(f"store {self.uri} has no level {factor}×; its levels are {self.level_factors}")
        if factor not in self._arrays:
            node = zarr.open_group(self.uri, mode="r")[self.levels[factor].array]
            assert isinstance(node, zarr.Array)
            self._arrays[factor] = node
        return self._arrays[factor]

    def overview(self) -> zarr.Array[Any]:
        """The 8×-reduced coverage array (``OVERVIEW_FACTOR``), uint8[C, H/8, W/8]."""
        return self.level_array(OVERVIEW_FACTOR)

    @property
    def array(self) -> zarr.Array[Any]:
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
        tile = decode_tile(self._read_planes(factor, cr, cc), self.groups)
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
            if index is None:
                if self._written is not None and (cr // n, cc // n) in self._written:
                    raise missing_shard(path)
                return {}
            return read_planes(path, index, cr % n, cc % n)
        r0, c0 = cr * CHUNK_PX, cc * CHUNK_PX
        self._check_present(factor, r0, c0)
        try:
            data = np.asarray(self.level_array(factor)[:, r0 : r0 + CHUNK_PX, c0 : c0 + CHUNK_PX])
        except UvilarError:
            raise
        except Exception as e:  # zarr's codecs raise their own types (e.g. a crc32c mismatch)
            raise UvilarError(
                f"cannot read chunk ({cr}, {cc}) of {self.uri}/{level.array} through zarr: {e}; "
                "check the store (rebuild it with `uvilar maps build --force` if it is corrupt)"
            ) from None
        planes = {}
        for k in np.flatnonzero(data.reshape(self.num_classes, -1).any(axis=1)):
            plane = np.zeros((CHUNK_PX, CHUNK_PX), np.uint8)
            plane[: data.shape[1], : data.shape[2]] = data[k]
            planes[int(k)] = plane
        return planes

    def _block_files(self, factor: int, listed: bool = True) -> bool:
        """True if level ``factor`` of this local store keeps one file per build block, as
        builds write it (``c/0/ROW/COL``, one block's square per chunk or shard), so that the
        metadata's list of written blocks names its files (and, if ``listed``, there is one).
        A store re-chunked by another zarr tool is not checked file by file."""
        if not self.local or (listed and self._written is None):
            return False
        if factor not in self._block_keyed:
            try:
                meta = json.loads(
                    read_input_text(self.path / self.levels[factor].array / "zarr.json", "json", "array metadata")
                )
                shape = meta["chunk_grid"]["configuration"]["chunk_shape"]
                keys = meta.get("chunk_key_encoding", {})
                side = SHARD_PX // factor
                self._block_keyed[factor] = (
                    list(shape) == [self.num_classes, side, side]
                    and keys.get("name") == "default"
                    and (keys.get("configuration") or {}).get("separator", "/") == "/"
                )
            except (UvilarError, OSError, ValueError, KeyError, TypeError, RecursionError):
                self._block_keyed[factor] = False
        return self._block_keyed[factor]

    def _check_present(self, factor: int, r0: int, c0: int) -> None:
        """Before zarr reads level pixels [r0, r0 + CHUNK_PX) × [c0, …) of a local store (where a
        missing file reads as zeros): raise if a listed block's file there is missing."""
        written = self._written
        if written is None or not self._block_files(factor):
            return
        side = SHARD_PX // factor  # level pixels of one build block: one shard or chunk per level
        for br in range(r0 // side, (r0 + CHUNK_PX - 1) // side + 1):
            for bc in range(c0 // side, (c0 + CHUNK_PX - 1) // side + 1):
                path = chunk_path(self.path, self.levels[factor].array, br, bc)
                if (br, bc) in written and not path.exists():
                    raise missing_shard(path)
                if os.path.lexists(path) and not path.is_file():  # zarr would block on a FIFO
                    raise not_regular_shard(path)

    def missing_files(self) -> list[Path]:
        """Shard and chunk files of every level that the metadata lists and the disk lacks
        (local stores; for stores without the list, a count against ``shards_written``)."""
        if not self.local:
            return []
        missing = []
        for f in self.level_factors:
            folder = self.path / self.levels[f].array
            if not self._block_files(f, listed=False):
                continue
            if self._written is not None:
                missing += [
                    p
                    for p in (chunk_path(self.path, self.levels[f].array, r, c) for r, c in sorted(self._written))
                    if not p.exists()
                ]
            else:
                written = self.metadata.stats.get("shards_written")
                found = sum(1 for p in (folder / "c").glob("*/*/*") if p.is_file())
                if isinstance(written, int) and found < written:
                    missing.append(folder / "c")
        return missing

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

    def _tiles_under(
        self, factor: int, row0: int, col0: int, height: int, width: int
    ) -> list[tuple[LevelTile, int, int]]:
        """Tiles under a level window (clipped to the level), with their first pixel (r, c)."""
        g = self.levels[factor].grid
        r_lo, r_hi = max(row0, 0), min(row0 + height, g.height_px)
        c_lo, c_hi = max(col0, 0), min(col0 + width, g.width_px)
        if r_lo >= r_hi or c_lo >= c_hi:
            return []
        return [
            (self._tile(factor, cr, cc), cr * CHUNK_PX, cc * CHUNK_PX)
            for cr in range(r_lo // CHUNK_PX, (r_hi - 1) // CHUNK_PX + 1)
            for cc in range(c_lo // CHUNK_PX, (c_hi - 1) // CHUNK_PX + 1)
        ]

    def _group_window(
        self,
        factor: int,
        tiles: list[tuple[LevelTile, int, int]],
        group: int,
        row0: int,
        col0: int,
        height: int,
        width: int,
    ) -> NDArray[np.uint8]:
        """Axis-aligned window of one class group → uint8[H, W(, lanes)]; zeros outside the store.
        ``tiles``: the tiles under the window (or more)."""
        g = self.levels[factor].grid
        lanes = len(self.groups[group])
        shape = (height, width) if lanes == 1 else (height, width, lanes)
        r_lo, r_hi = max(row0, 0), min(row0 + height, g.height_px)
        c_lo, c_hi = max(col0, 0), min(col0 + width, g.width_px)
        inside = (r_lo, r_hi, c_lo, c_hi) == (row0, row0 + height, col0, col0 + width)
        out = np.empty(shape, np.uint8) if inside else np.zeros(shape, np.uint8)
        for tile, r, c in tiles:
            a0, a1 = max(r_lo, r), min(r_hi, r + CHUNK_PX)
            b0, b1 = max(c_lo, c), min(c_hi, c + CHUNK_PX)
            if a0 >= a1 or b0 >= b1:
                continue
            src = tile.groups[group]
            dst = out[a0 - row0 : a1 - row0, b0 - col0 : b1 - col0]
            if src is not None:
                dst[...] = src[a0 - r : a1 - r, b0 - c : b1 - c]
            elif inside:
                dst[...] = 0
        return out

    def _warp_source(
        self,
        factor: int,
        group: int,
        tiles: list[tuple[LevelTile, int, int]],
        r0: int,
        c0: int,
        r1: int,
        c1: int,
        box_px: int = 0,
    ) -> tuple[NDArray[np.uint8], int, int]:
        """An image holding level window [r0, r1) × [c0, c1) of a group (box-filtered
        ``box_px`` × ``box_px`` if > 0), and the level pixel of its (0, 0).

        One tile when the window lies in it (no copy); else the window assembled from the
        tiles, with a margin inside those tiles, and kept: consecutive crops along a drive
        (a few pixels apart) warp from it again without copying or filtering.
        """
        if len(tiles) == 1 and not box_px:
            tile, r, c = tiles[0]
            src = tile.groups[group]
            assert src is not None
            return src, r, c
        key = (factor, group, box_px)
        kept = self._windows.get(key)
        reused = 0
        if kept is not None:
            (vr0, vc0, vr1, vc1), image, ir0, ic0, reused = kept
            if vr0 <= r0 and vc0 <= c0 and r1 <= vr1 and c1 <= vc1:
                self._windows[key] = ((vr0, vc0, vr1, vc1), image, ir0, ic0, reused + 1)
                return image, ir0, ic0
        halo = box_px // 2 + 1 if box_px else 0  # filtered pixels this close to an edge are wrong
        # a wider margin once windows get reused (a drive): filtering costs more than copying
        m = _WINDOW_MARGIN_PX * (3 if box_px and reused >= 2 else 1)
        t_r0, t_c0 = min(t[1] for t in tiles), min(t[2] for t in tiles)
        t_r1, t_c1 = max(t[1] for t in tiles) + CHUNK_PX, max(t[2] for t in tiles) + CHUNK_PX
        wr0, wc0 = min(r0 - halo, max(r0 - halo - m, t_r0)), min(c0 - halo, max(c0 - halo - m, t_c0))
        wr1, wc1 = max(r1 + halo, min(r1 + halo + m, t_r1)), max(c1 + halo, min(c1 + halo + m, t_c1))
        image = self._group_window(factor, tiles, group, wr0, wc0, wr1 - wr0, wc1 - wc0)
        if box_px:
            image = box_filter(image, box_px)
        self._windows[key] = ((wr0 + halo, wc0 + halo, wr1 - halo, wc1 - halo), image, wr0, wc0, 0)
        return image, wr0, wc0

    def read_window(self, row0: int, col0: int, height: int, width: int, factor: int = 1) -> NDArray[np.uint8]:
        """Axis-aligned window of level ``factor`` → uint8[H, W, C] (channel last); zeros outside."""
        if factor not in self.levels:
            raise UvilarError(f"store {self.uri} has no level {factor}×; its levels are {self.level_factors}")
        tiles = self._tiles_under(factor, row0, col0, height, width)
        out = np.zeros((height, width, self.num_classes), np.uint8)
        for g in range(self.num_groups):
            if any(t[0].groups[g] is not None for t in tiles):
                window = self._group_window(factor, tiles, g, row0, col0, height, width)
                out[..., list(self.groups[g])] = window.reshape(height, width, -1)
        return out

    def read(self, row0: int, col0: int, height: int, width: int, factor: int = 1) -> NDArray[np.uint8]:
        """Axis-aligned window of level ``factor`` → uint8[C, H, W]; zeros outside the store."""
        return np.ascontiguousarray(self.read_window(row0, col0, height, width, factor).transpose(2, 0, 1))

    def sampling(self, resolution_m: float, sampling: str = "exact") -> tuple[int, int, bool]:
        """(level factor, footprint s, box) a crop at ``resolution_m`` uses; see
        :func:`uvilar.maps.sampling.sampling_plan`."""
        return sampling_plan(self.resolution_m, self.level_factors, resolution_m, sampling)

    def crop(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        size_m: float,
        resolution_m: float | None = None,
        channels_last: bool = False,
        sampling: str = "exact",
    ) -> NDArray[np.uint8]:
        """Rotated crop around a pose → uint8[C, S, S] (``S = round(size_m / resolution_m)``).

        The crop is in the frame of the pose (heading-up, pose at the centre; see
        :mod:`uvilar.maps.grid`), zero outside the map. ``resolution_m`` defaults to the
        store's; finer crops are bilinear. A coarser crop pixel is an area average of the
        store's raster (never a point sample), by ``sampling``:

        - ``"exact"`` (default): the mean of s × s bilinear samples of full resolution
          (``s = ceil(resolution_m / store resolution)``) over the rotated pixel;
        - ``"box"``: full resolution box-filtered s × s, axis-aligned, then one bilinear
          sample: the same footprint unrotated; a few % from exact on thin classes, and
          along a drive several times faster (the filtered window is reused);
        - ``"level"``: one bilinear sample of the pyramid level at the crop's resolution:
          fastest, reads the least, and blurrier by about one crop pixel.

        Reads only the chunks under the rotated window and warps only the class groups
        present there.
        """
        res = self.resolution_m if resolution_m is None else float(resolution_m)
        size_px = crop_size_px(size_m, res)
        if self.coverage is not None:
            self._check_covered(x_m, y_m, yaw_rad, size_m)
        factor, s, box = self.sampling(res, sampling)
        per_px = 1 if box else s  # samples per crop pixel side
        n = size_px * per_px
        m = crop_affine(self.levels[factor].grid, x_m, y_m, yaw_rad, n, res / per_px)
        (a, b, tx), (c, d, ty) = m.tolist()
        if box and s % 2 == 0:  # the filtered pixel i is centred at i − ½
            tx, ty = tx + 0.5, ty + 0.5
        # bounding box of the crop in level pixels (+1 px margin for bilinear)
        lo, hi = -0.5, n - 0.5
        us = (a * lo + b * lo, a * hi + b * lo, a * lo + b * hi, a * hi + b * hi)
        vs = (c * lo + d * lo, c * hi + d * lo, c * lo + d * hi, c * hi + d * hi)
        c0, c1 = math.floor(min(us) + tx) - 1, math.ceil(max(us) + tx) + 2
        r0, r1 = math.floor(min(vs) + ty) - 1, math.ceil(max(vs) + ty) + 2
        halo = s // 2 + 1 if box else 0  # the box filter reads this far beyond
        tiles = self._tiles_under(factor, r0 - halo, c0 - halo, r1 - r0 + 2 * halo, c1 - c0 + 2 * halo)
        k = self.num_classes
        out = np.empty((size_px, size_px, k) if channels_last else (k, size_px, size_px), np.uint8)
        for g in range(self.num_groups):
            classes = self.groups[g]
            if not any(t[0].groups[g] is not None for t in tiles):
                if channels_last:
                    out[..., list(classes)] = 0
                else:
                    out[list(classes)] = 0
                continue
            src, origin_r, origin_c = self._warp_source(factor, g, tiles, r0, c0, r1, c1, s if box else 0)
            m_local = np.array([[a, b, tx - origin_c], [c, d, ty - origin_r]])
            warped = warp_group(src, m_local, n)
            write_group(out, warped if box else reduce_supersampled(warped, s), classes, channels_last)
        return out

    def covers(self, x_m: float, y_m: float) -> bool:
        """Whether the point lies inside the grid and, for a corridor build, inside a block it built."""
        x0, y0, x1, y1 = self.grid.bounds_m
        if not (x0 <= x_m < x1 and y0 < y_m <= y1):
            return False
        if self.coverage is None:
            return True
        col, row = self.grid.world_to_pixel(x_m, y_m)
        return (int(row) // SHARD_PX, int(col) // SHARD_PX) in self.coverage

    def _check_covered(self, x_m: float, y_m: float, yaw_rad: float, size_m: float) -> None:
        """Refuse a crop of a corridor store that reaches a block of the grid it did not build."""
        assert self.coverage is not None
        half = size_m / math.sqrt(2.0) + 2 * self.resolution_m  # the rotated square's reach, + bilinear margin
        corners = [(x_m + dx * half, y_m + dy * half) for dx, dy in ((-1, -1), (1, -1), (-1, 1), (1, 1))]
        del yaw_rad  # the disc around the pose bounds every rotation: refuse what any rotation would need
        us, vs = self.grid.world_to_pixel([c[0] for c in corners], [c[1] for c in corners])
        rows = range(
            max(0, math.floor(min(vs)) // SHARD_PX), min(self.grid.height_px - 1, math.floor(max(vs))) // SHARD_PX + 1
        )
        cols = range(
            max(0, math.floor(min(us)) // SHARD_PX), min(self.grid.width_px - 1, math.floor(max(us))) // SHARD_PX + 1
        )
        missing = [(r, c) for r in rows for c in cols if (r, c) not in self.coverage]
        if missing:
            raise UvilarError(
                f"the crop at ({x_m:.1f}, {y_m:.1f}) of {size_m:g} m reaches outside the corridor store {self.uri} was "
                f"built for ({len(missing)} block(s) not built, e.g. row {missing[0][0]}, col {missing[0][1]}); "
                "rebuild it with a larger --radius-m or without --around"
            )

    def crop_valid(
        self, x_m: float, y_m: float, yaw_rad: float, size_m: float, resolution_m: float | None = None
    ) -> NDArray[np.bool_]:
        """bool[S, S]: True where the crop's pixel centres lie inside the store's grid (and, for a
        corridor build, inside the blocks it built)."""
        res = self.resolution_m if resolution_m is None else float(resolution_m)
        size_px = crop_size_px(size_m, res)
        m = crop_affine(self.grid, x_m, y_m, yaw_rad, size_px, res)
        jj, ii = np.meshgrid(np.arange(size_px), np.arange(size_px))
        col = m[0, 0] * jj + m[0, 1] * ii + m[0, 2]
        row = m[1, 0] * jj + m[1, 1] * ii + m[1, 2]
        g = self.grid
        result: NDArray[np.bool_] = (
            (col >= -0.5) & (col <= g.width_px - 0.5) & (row >= -0.5) & (row <= g.height_px - 0.5)
        )
        if self.coverage is not None:
            br = np.floor((row + 0.5) / SHARD_PX).astype(np.int64)
            bc = np.floor((col + 0.5) / SHARD_PX).astype(np.int64)
            keys = np.where(result, br * (g.width_px // SHARD_PX + 1) + bc, -1)
            covered = np.array([r * (g.width_px // SHARD_PX + 1) + c for r, c in self.coverage], np.int64)
            result &= np.isin(keys, covered)
        return result


def open_store(path: str | Path, cache_mb: float = 256.0, *, allow_remote: bool = False) -> TileStore:
    """Open a complete tile store for reading: a local folder, or an fsspec URL (``s3://…``) only
    where remote stores are allowed (``allow_remote=True`` or ``UVILAR_ALLOW_REMOTE_STORES=1``) and
    its scheme is listed (:func:`uvilar.maps.metadata.check_remote_allowed`); any other URL is a
    :class:`UvilarError` naming it and how to allow it, before any connection is made."""
    return TileStore(path, cache_mb=cache_mb, allow_remote=allow_remote)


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
