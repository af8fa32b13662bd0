"""The work of a map build that runs in worker processes: cut features into blocks, rasterize a block.

Module-level functions (picklable by name) that import no zarr (:mod:`uvilar.maps` loads its
store reader lazily), so that a spawned worker starts in a fraction of the builder's import time:
:func:`spill_raw` (the geometry stage of one batch), :func:`rasterize_block` (draw, pyramid and
encode one block, class by class); every worker's initializer is :func:`uvilar.workers.die_with_parent`.
:class:`Corridor` is the set of blocks a corridor build (``maps build --around``) keeps: features that
reach none of them are dropped before they are cut, and pieces of the other blocks after.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray

from uvilar.io import temporary_name, write_text_atomic
from uvilar.maps.features import Feature, RawFeatures
from uvilar.maps.raster import DrawRecord, render_plane
from uvilar.maps.shards import CHUNK_PX, OVERVIEW_FACTOR, BlockWriter
from uvilar.maps.spill import MARGIN_PX, SpilledBatch, SpillSettings, read_block, spill_batch

MAX_LONLAT_BOXES = 512  # kept blocks above which raw batches are projected whole (the box test would cost more)


@dataclass(frozen=True)
class Corridor:
    """The blocks (global ``(row, col)`` of :mod:`uvilar.maps.spill`'s grid) within ``radius_m`` of some
    poses: what a corridor build rasterizes. ``describe`` is recorded in the store (what built it).

    A block is kept when its square (``block_m`` a side) comes closer than ``radius_m`` to a pose. Every
    kept block is built exactly as a full build builds it (the same features, cut the same way), so a
    crop inside the kept blocks equals the full build's; the store records them as its coverage.
    """

    blocks: frozenset[tuple[int, int]]
    block_m: float
    radius_m: float
    describe: dict[str, Any] = field(default_factory=dict, compare=False)
    # the store CRS: with it, raw WGS84 batches are thinned before they are projected (:meth:`raw_near`)
    crs: str | None = None
    _table: tuple[int, int, NDArray[np.int32]] = field(init=False, repr=False, compare=False)
    _lonlat: NDArray[np.float64] | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rows = [r for r, _ in self.blocks] or [0]
        cols = [c for _, c in self.blocks] or [0]
        r0, c0 = min(rows), min(cols)
        grid = np.zeros((max(rows) - r0 + 1, max(cols) - c0 + 1), np.int32)
        for r, c in self.blocks:
            grid[r - r0, c - c0] = 1
        table = np.zeros((grid.shape[0] + 1, grid.shape[1] + 1), np.int32)
        table[1:, 1:] = grid.cumsum(0).cumsum(1)  # summed-area table: any kept block in a range, in O(1)
        object.__setattr__(self, "_table", (r0, c0, table))

    @classmethod
    def around(
        cls, xy_m: ArrayLike, radius_m: float, block_m: float, describe: dict[str, Any] | None = None
    ) -> Corridor:
        """The blocks within ``radius_m`` of the points ``xy_m`` (float[N, 2], the store CRS, metres)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        blocks: set[tuple[int, int]] = set()
        reach = int(np.ceil(radius_m / block_m)) + 1
        col = np.floor(xy[:, 0] / block_m).astype(np.int64)
        row = np.floor(-xy[:, 1] / block_m).astype(np.int64)
        for dr in range(-reach, reach + 1):
            for dc in range(-reach, reach + 1):
                r, c = row + dr, col + dc
                # the distance from each point to block (r, c): x ∈ [c·B, (c+1)·B], y ∈ [−(r+1)·B, −r·B]
                dx = np.maximum(0.0, np.maximum(c * block_m - xy[:, 0], xy[:, 0] - (c + 1) * block_m))
                dy = np.maximum(0.0, np.maximum(-(r + 1) * block_m - xy[:, 1], xy[:, 1] + r * block_m))
                near = np.hypot(dx, dy) < radius_m
                blocks.update(zip(r[near].tolist(), c[near].tolist(), strict=True))
        return cls(frozenset(blocks), block_m, radius_m, dict(describe or {}))

    def any_in(self, r0: ArrayLike, r1: ArrayLike, c0: ArrayLike, c1: ArrayLike) -> NDArray[np.bool_]:
        """Per range (rows r0..r1 × cols c0..c1, inclusive): whether it holds a kept block."""
        br0, bc0, table = self._table
        h, w = table.shape[0] - 1, table.shape[1] - 1
        a0 = np.clip(np.asarray(r0) - br0, 0, h)
        a1 = np.clip(np.asarray(r1) - br0 + 1, 0, h)
        b0 = np.clip(np.asarray(c0) - bc0, 0, w)
        b1 = np.clip(np.asarray(c1) - bc0 + 1, 0, w)
        total = table[a1, b1] - table[a0, b1] - table[a1, b0] + table[a0, b0]
        result: NDArray[np.bool_] = (a1 > a0) & (b1 > b0) & (total > 0)
        return result

    def reaching(self, feats: Sequence[Feature], resolution_m: float) -> list[Feature]:
        """The features whose bounds, padded by more than a cut adds (line width, the spill's margin), come
        near a kept block; the others can draw nothing there. Their order is kept."""
        if not feats:
            return []
        bounds = shapely.bounds(np.array([f.geometry for f in feats], dtype=object))
        pad = np.array([f.width_m for f in feats], np.float64) + (MARGIN_PX + 2) * resolution_m
        b = self.block_m
        ok = np.isfinite(bounds).all(axis=1)
        bounds = np.where(ok[:, None], bounds, 0.0)
        keep = ok & self.any_in(
            np.floor(-(bounds[:, 3] + pad) / b).astype(np.int64),
            np.floor(-(bounds[:, 1] - pad) / b).astype(np.int64),
            np.floor((bounds[:, 0] - pad) / b).astype(np.int64),
            np.floor((bounds[:, 2] + pad) / b).astype(np.int64),
        )
        return [f for f, k in zip(feats, keep.tolist(), strict=True) if k]

    def _lonlat_boxes(self) -> NDArray[np.float64] | None:
        """(west, south, east, north) of each kept block grown by a whole block on every side (more than
        any line width and the spill's margin add), in WGS84; None without a CRS or for huge corridors."""
        if self.crs is None or len(self.blocks) > MAX_LONLAT_BOXES:
            return None
        if self._lonlat is not None:
            return self._lonlat
        from uvilar.proj import transform_xy, transformer

        b = self.block_m
        keys = np.array(sorted(self.blocks), np.float64)
        x0, x1 = (keys[:, 1] - 1) * b, (keys[:, 1] + 2) * b
        y0, y1 = -(keys[:, 0] + 2) * b, -(keys[:, 0] - 1) * b
        t = np.linspace(0.0, 1.0, 5)  # points along each edge: the box's image in lon/lat is curved
        xs = np.concatenate([x0[:, None] + (x1 - x0)[:, None] * t, x0[:, None] + 0 * t, x1[:, None] + 0 * t], axis=1)
        ys = np.concatenate(
            [y0[:, None] + 0 * t, y0[:, None] + (y1 - y0)[:, None] * t, y0[:, None] + (y1 - y0)[:, None] * t], axis=1
        )
        xs = np.concatenate([xs, x0[:, None] + (x1 - x0)[:, None] * t], axis=1)
        ys = np.concatenate([ys, y1[:, None] + 0 * t], axis=1)
        lon, lat = transform_xy(transformer(self.crs, "EPSG:4326"), xs, ys)
        boxes: NDArray[np.float64] = np.stack([lon.min(1), lat.min(1), lon.max(1), lat.max(1)], axis=1)
        object.__setattr__(self, "_lonlat", boxes)
        return boxes

    def raw_near(self, raw: RawFeatures) -> RawFeatures:
        """``raw`` (WGS84 WKB, :class:`~uvilar.maps.features.RawFeatures`) without the elements whose lon/lat
        box is far from every kept block (a block away or more): they need not be projected. The kept
        features keep their order; :meth:`reaching` and :meth:`only_kept` still decide exactly."""
        boxes = self._lonlat_boxes()
        if boxes is None or not len(raw) or raw.crs != self.crs:
            return raw
        eb = shapely.bounds(raw.geometries())  # NaN for an empty element: it draws nothing
        near = (
            (eb[:, None, 0] <= boxes[None, :, 2])
            & (eb[:, None, 2] >= boxes[None, :, 0])
            & (eb[:, None, 1] <= boxes[None, :, 3])
            & (eb[:, None, 3] >= boxes[None, :, 1])
        ).any(axis=1)
        if near.all():
            return raw
        index = np.cumsum(near) - 1
        out = RawFeatures(raw.crs, wkb=[w for w, k in zip(raw.wkb, near.tolist(), strict=True) if k])
        for g, k, w, sid in zip(raw.geometry, raw.class_index, raw.width_m, raw.source_id, strict=True):
            if near[g]:
                out.add(int(index[g]), k, w, sid)
        return out

    def only_kept(self, batch: SpilledBatch) -> SpilledBatch:
        """``batch`` with the records of blocks outside the corridor dropped."""
        records = {k: v for k, v in batch.records.items() if k in self.blocks}
        return replace(batch, records=records)


@dataclass(frozen=True)
class BlockTask:
    """One block to rasterize: its spill file, where its done marker goes, its place in the store."""

    store_path: str
    spill_file: str
    done_file: str
    row: int  # block row in the store (shard index)
    col: int
    num_classes: int
    block_px: int
    # fsync every file (uvilar.io's atomic writes); False: plain writes, the build syncs once at the end
    # (maps.shards.write_chunk_file), and the marker is renamed into place after the block's files
    durable: bool = True


def rasterize_block(task: BlockTask) -> dict[str, Any]:
    """Render one block from its spill file and write it as one shard of every pyramid level
    (area-averaged 2×, 4×, 8× from the plane in memory: no second pass). Returns its stats,
    with the seconds of each stage (``STAGES``).

    Class by class (records keep their order within a class, all a class's drawing depends on),
    so that one class plane is held at a time. What is non-empty is known from drawing (each
    class's drawn box and chunks), never found by scanning: the pyramid, the encoder and the
    pixel counts touch only those."""
    t = time.thread_time()  # "raster": the spill read back and the drawing
    by_class: dict[int, list[DrawRecord]] = {}
    for rec in read_block(Path(task.spill_file)):
        by_class.setdefault(rec.class_index, []).append(rec)
    pixels = np.zeros(task.num_classes, np.int64)
    coverage = np.zeros(task.num_classes, np.float64)
    writer = BlockWriter(task.num_classes)
    raster, counts = time.thread_time() - t, 0.0
    for k in sorted(by_class):
        t = time.thread_time()
        plane, box, cells = render_plane(by_class.pop(k), task.block_px, CHUNK_PX)
        raster += time.thread_time() - t
        if box[0] >= box[1]:
            continue
        levels = writer.add(k, plane, box, cells)
        t = time.thread_time()  # the pixel and area counts, with the pyramid's reductions
        r0, r1, c0, c1 = box
        pixels[k] = np.count_nonzero(plane[r0:r1, c0:c1])
        # area from the 8× box averages: exact up to their rounding, 64× less to add
        coverage[k] = float(levels[OVERVIEW_FACTOR].sum(dtype=np.uint64)) * OVERVIEW_FACTOR**2 / 255.0
        counts += time.thread_time() - t
    written = writer.write(task.store_path, task.row, task.col, task.durable)
    seconds = {**writer.seconds, "raster": raster}
    seconds["pyramid"] = seconds.get("pyramid", 0.0) + counts
    if not written:
        pixels[:] = 0
        coverage[:] = 0
    stats = {
        "row": task.row,
        "col": task.col,
        "written": written,
        "pixels": pixels.tolist(),
        "coverage": coverage.tolist(),
        "seconds": seconds,
    }
    if task.durable:
        write_text_atomic(task.done_file, json.dumps(stats))
    else:  # renamed into place (a killed worker leaves no torn marker), synced with the store at the end
        tmp = temporary_name(task.done_file)
        tmp.write_text(json.dumps(stats))
        os.replace(tmp, task.done_file)
    return stats


def spill_raw(raw: Any, settings: SpillSettings, corridor: Corridor | None = None) -> tuple[SpilledBatch, float]:
    """Project a batch of raw features and cut it into blocks (the geometry stage, in a worker); with a
    ``corridor``, only what reaches its blocks."""
    t = time.thread_time()
    if corridor is not None:
        raw = corridor.raw_near(raw)
    feats = raw.features()
    if corridor is None:
        return spill_batch(feats, settings), time.thread_time() - t
    spilled = corridor.only_kept(spill_batch(corridor.reaching(feats, settings.resolution_m), settings))
    return spilled, time.thread_time() - t


def warm_up() -> None:
    """A no-op task: starting it makes a worker import this module while the parent spills."""
