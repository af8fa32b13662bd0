"""Build a tile store from any feature source: spill → rasterize block by block → zarr.

1. Stream the source's features into per-block spill files (bounded memory).
   An OSM source hands over unprojected batches (libosmium's WKB): this process reads, the
   worker processes project, clip and buffer them (:mod:`uvilar.maps.blocks`), and the batches
   are appended in the source's order, so the spill is the same for any number of workers.
2. Rasterize each block (= one zarr shard, ``SHARD_PX`` square, all classes) and write
   it, class by class, touching only what was drawn (each class's drawn box and chunks: no
   emptiness scans); blocks are independent, so they run in worker processes (``workers``) or as
   tasks on a Dask distributed cluster (``scheduler``), each writing disjoint shards.
3. Mark the store complete and move it into place.

A corridor build (``around``: a :class:`~uvilar.maps.blocks.Corridor`, ``maps build --around``) keeps
only the blocks within a radius of some poses: features that reach none of them are dropped before
they are cut, the pieces of other blocks after; every kept block is the full build's, bit for bit.
The store records the kept blocks as its coverage (``stats["coverage_blocks"]``): a crop that reaches
outside them is refused (:meth:`uvilar.maps.store.TileStore.crop`), never silently empty.

The build lives in ``OUT.partial/`` until it finishes, so readers never see half a
store. ``OUT.partial/lock.json`` names the build that holds the folder (:mod:`uvilar.maps.lock`):
a second build of the same ``OUT`` fails at once. ``OUT.partial/build.json`` records the build
key; a rerun with the same key resumes (finished blocks have a marker in ``_done/``), a
different key starts afresh. A finished store with the same key is reused; ``force``
rebuilds it, and replaces only a store uvilar wrote (:mod:`uvilar.maps.outputs`), swapped in
whole once the new one is complete. Limits are checked before any work: the grid's size
(``max_pixels``), then, while spilling, the disk space the spill may take.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import os
import shutil
import time
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import zarr
from tqdm import tqdm

from uvilar import __version__
from uvilar.errors import UvilarError, require
from uvilar.io import move_into_place
from uvilar.maps import lock
from uvilar.maps.blocks import BlockTask, Corridor, rasterize_block, spill_raw, warm_up
from uvilar.maps.features import FeatureSource
from uvilar.maps.grid import Grid
from uvilar.maps.outputs import (
    check_build_folder,
    check_not_input,
    check_out_parent,
    clear_build_folder,
    reusable_store,
)
from uvilar.maps.spill import (
    BATCH,
    SPILL_FORMAT,
    SpilledBatch,
    Spiller,
    block_name,
    spill_batch,
)
from uvilar.maps.store import (
    ARRAY_NAME,
    FORMAT_VERSION,
    SHARD_PX,
    StoreMetadata,
    create_level_arrays,
    write_metadata,
)
from uvilar.system import usable_cpus
from uvilar.workers import process_pool

# the largest grid a build makes unless told otherwise (--max-pixels): 100 gigapixels, e.g.
# 79 km × 79 km at 0.25 m/px; empty blocks cost nothing, but every block may get a spill file
MAX_GRID_PIXELS = 100 * 10**9
SPILL_DISK_SHARE = 0.9  # of the free space where the build folder is
WORKER_DIED = (
    "a map-build worker process died (killed, or out of memory); rerun the same command to resume "
    "from the finished blocks (with fewer --workers if memory is short)"
)
MIN_MAP_PX = 16  # the coarsest --resolution still puts this many pixels across the map


@dataclass(frozen=True)
class BuildResult:
    path: Path
    reused: bool
    seconds: float
    metadata: StoreMetadata
    # CPU seconds spent in each stage (``STAGES``; the working thread's, so that a Dask worker's own
    # threads are not counted), summed over the processes; empty when reused
    stage_seconds: dict[str, float] = field(default_factory=dict)


STAGES = ("read", "geometry", "raster", "pyramid", "encode")
# features per spill batch: the batches the spill cuts, whoever cuts them (spill.BATCH)
SPILL_BATCH = BATCH


def build_key(
    source: FeatureSource, resolution_m: float, clip_box: Any, corridor: Corridor | None = None
) -> tuple[str, dict[str, Any]]:
    desc: dict[str, Any] = {
        "source": {k: v for k, v in source.describe().items() if k not in ("path",)},
        "crs": source.crs,
        "classes": [c.to_dict() for c in source.classes],
        "resolution_m": resolution_m,
        "clip_box_m": clip_box,
        "format_version": FORMAT_VERSION,
        "builder": __version__,
    }
    if corridor is not None:  # a different corridor is a different store (and never resumes this one)
        blocks = json.dumps(sorted(corridor.blocks)).encode()
        desc["corridor"] = {"radius_m": corridor.radius_m, "blocks_sha256": hashlib.sha256(blocks).hexdigest()}
    text = json.dumps(desc, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest(), desc


def _distributed() -> ModuleType:
    return require("distributed", "dask", "--scheduler (map builds on a Dask cluster)")


def _run_tasks(
    tasks: list[BlockTask], pool: ProcessPoolExecutor | None, scheduler: str | None, bar: tqdm[Any]
) -> Iterator[dict[str, Any]]:
    if scheduler:
        distributed = _distributed()
        Client, as_completed = distributed.Client, distributed.as_completed
        try:
            client = Client(scheduler, timeout="10s", set_as_default=False)
        except OSError as e:
            raise UvilarError(
                f"cannot connect to Dask scheduler {scheduler}: {e}; "
                "start one with `dask scheduler` or check the address"
            ) from None
        try:
            futures = client.map(rasterize_block, tasks, pure=False)
            for fut in as_completed(futures, loop=client.loop):
                bar.update(1)
                yield fut.result()
        finally:
            client.close()
    elif pool is not None:
        try:
            # one block at a time, the largest spill first (the longest tasks start first and the small ones
            # fill in at the end: no tail where one worker draws a big block while the others wait)
            for stats in pool.map(rasterize_block, _largest_first(tasks)):
                bar.update(1)
                yield stats
        except BrokenProcessPool:
            raise UvilarError(WORKER_DIED) from None
    else:
        for t in tasks:
            stats = rasterize_block(t)
            bar.update(1)
            yield stats


def _largest_first(tasks: list[BlockTask]) -> list[BlockTask]:
    """The tasks by the size of their spill file, largest first (a block's work grows with its records)."""
    return sorted(tasks, key=lambda t: -os.path.getsize(t.spill_file))


def _spill(
    source: FeatureSource,
    spill_dir: Path,
    resolution_m: float,
    block_px: int,
    clip_box: tuple[float, float, float, float] | None,
    quiet: bool,
    max_pixels: int,
    pool: ProcessPoolExecutor | None = None,
    seconds: dict[str, float] | None = None,
    corridor: Corridor | None = None,
) -> dict[str, Any]:
    """Stream the source into per-block spill files; returns the spill's summary.

    A source with ``raw_batches()`` (:class:`~uvilar.maps.osm.OsmSource`) hands over unprojected
    batches: this process reads (the "read" stage), ``pool``'s workers project and cut them
    ("geometry"), and their results are appended in the source's order, so that the spill is the
    same for any number of workers."""
    if spill_dir.exists():
        shutil.rmtree(spill_dir)
    spill_dir.mkdir(parents=True)
    seconds = {} if seconds is None else seconds
    # the spill may fill the disk up to a margin: a build never leaves the disk full
    max_bytes = int(shutil.disk_usage(spill_dir).free * SPILL_DISK_SHARE)
    kind = Spiller if corridor is None else _CorridorSpiller
    spiller = kind(
        spill_dir, resolution_m, block_px, clip_box, max_blocks=max(1, max_pixels // block_px**2), max_bytes=max_bytes
    )
    if isinstance(spiller, _CorridorSpiller) and corridor is not None:
        spiller.corridor = corridor
    raw_batches = getattr(source, "raw_batches", None)
    with tqdm(desc="read features", unit=" feat", disable=quiet, dynamic_ncols=True) as bar:
        if raw_batches is None:
            t = time.thread_time()
            for feat in source.features():
                spiller.add(feat)
                bar.update(1)
            spiller.flush()
            seconds["read"] = seconds.get("read", 0.0) + time.thread_time() - t
        else:
            _spill_raw(raw_batches(batch_features=SPILL_BATCH), spiller, pool, bar, seconds, corridor)
    if not spiller.blocks:
        names = ", ".join(c.name for c in source.classes)
        where = f" within {corridor.radius_m:g} m of the --around poses" if corridor is not None else ""
        raise UvilarError(
            f"no map features of any class ({names}) in {source.describe().get('path')}"
            f"{' inside the map box' if clip_box else ''}{where}; check the input, --bbox, "
            f"{'--around, --radius-m, ' if corridor is not None else ''}the taxonomy"
        )
    spanned = set(spiller.blocks)
    if corridor is not None:  # the grid spans the corridor (where the map box reaches), empty blocks too
        spanned |= {
            b for b in corridor.blocks if clip_box is None or _block_in_box(b, clip_box, block_px * resolution_m)
        }
    rows = [r for r, _ in spanned]
    cols = [c for _, c in spanned]
    summary = {
        "spill_format": SPILL_FORMAT,
        "blocks": sorted(spiller.blocks),
        "row0": min(rows),
        "col0": min(cols),
        "rows": max(rows) - min(rows) + 1,
        "cols": max(cols) - min(cols) + 1,
        "features": spiller.num_features,
        "features_per_class": {str(k): v for k, v in sorted(spiller.per_class.items())},
    }
    if corridor is not None:
        summary["coverage"] = sorted(spanned & corridor.blocks)
    (spill_dir / "summary.json").write_text(json.dumps(summary))
    return summary


def _block_in_box(block: tuple[int, int], box: tuple[float, float, float, float], block_m: float) -> bool:
    """Whether block (row, col) overlaps ``box`` (min_x, min_y, max_x, max_y, CRS metres)."""
    row, col = block
    return (
        col * block_m < box[2]
        and (col + 1) * block_m > box[0]
        and -(row + 1) * block_m < box[3]
        and -row * block_m > box[1]
    )


class _CorridorSpiller(Spiller):
    """A :class:`Spiller` that keeps only what reaches its corridor's blocks (see :class:`Corridor`)."""

    corridor: Corridor

    def _process(self) -> None:
        feats, self._pending = self._pending, []
        if feats:
            self.add_spilled(spill_batch(self.corridor.reaching(feats, self.resolution_m), self.settings))

    def add_spilled(self, batch: SpilledBatch) -> None:
        super().add_spilled(self.corridor.only_kept(batch))


def _spill_raw(
    batches: Iterator[Any],
    spiller: Spiller,
    pool: ProcessPoolExecutor | None,
    bar: tqdm[Any],
    seconds: dict[str, float],
    corridor: Corridor | None = None,
) -> None:
    """Spill raw batches, projected and cut here or by ``pool`` (a few batches in flight)."""
    pending: deque[Future[tuple[SpilledBatch, float]]] = deque()
    # batches read ahead of the geometry: enough that reading goes on while the workers still import
    in_flight = 4 * getattr(pool, "_max_workers", 1) + 2

    def take(done: tuple[SpilledBatch, float], n: int) -> None:
        spiller.add_spilled(done[0])
        seconds["geometry"] = seconds.get("geometry", 0.0) + done[1]
        bar.update(n)

    t_read = 0.0
    t = time.thread_time()
    sizes: deque[int] = deque()
    try:
        for raw in batches:
            t_read += time.thread_time() - t
            if pool is None:
                take(spill_raw(raw, spiller.settings, corridor), len(raw))
            else:
                pending.append(pool.submit(spill_raw, raw, spiller.settings, corridor))
                sizes.append(len(raw))
                while len(pending) >= in_flight:
                    take(pending.popleft().result(), sizes.popleft())
            t = time.thread_time()
        while pending:
            take(pending.popleft().result(), sizes.popleft())
    except BrokenProcessPool:
        raise UvilarError(WORKER_DIED) from None
    finally:
        for fut in pending:
            fut.cancel()
    seconds["read"] = seconds.get("read", 0.0) + t_read
    spiller.flush()


def build_store(
    source: FeatureSource,
    out: str | Path,
    *,
    resolution_m: float = 0.25,
    workers: int | None = 1,
    scheduler: str | None = None,
    force: bool = False,
    quiet: bool = False,
    clip_box_m: tuple[float, float, float, float] | None = None,
    max_pixels: int = MAX_GRID_PIXELS,
    around: Corridor | None = None,
) -> BuildResult:
    """Build (or reuse) the tile store of ``source`` at ``out``. See the module docstring.

    ``workers``: rasterizing processes (never more than there are blocks); 1 (the default)
    builds in this process, None uses every CPU this process may use
    (:func:`uvilar.system.usable_cpus`, the CLI's default). The store is the same for any count.
    ``clip_box_m`` (min_x, min_y, max_x, max_y in the CRS) limits the map; by default the
    source's own :meth:`~uvilar.maps.features.FeatureSource.clip_box_m` (an OSM extract's box, or
    its --bbox; None for a nuScenes map).
    ``max_pixels``: the largest grid (width × height) built; a bigger one is refused before
    any work. ``force`` replaces an existing store only if uvilar wrote it
    (:func:`uvilar.maps.outputs.check_replaceable`). ``around``: build only the corridor's blocks
    (:class:`~uvilar.maps.blocks.Corridor`, made with this ``resolution_m``'s block size); the grid
    limits are then checked on the corridor.
    """
    t_start = time.perf_counter()
    if clip_box_m is None:
        clip_box_m = source.clip_box_m()
    out = Path(out)
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise UvilarError(f"--resolution must be a finite number > 0 metres per pixel, got {resolution_m}")
    if workers is None:
        workers = usable_cpus()
    if workers < 1:
        raise UvilarError(f"--workers must be ≥ 1, got {workers}")
    if not max_pixels >= 1:
        raise UvilarError(f"--max-pixels must be ≥ 1, got {max_pixels}")
    check_resolution_fits(clip_box_m or source.bounds(), resolution_m)
    if around is not None:
        if not math.isclose(around.block_m, SHARD_PX * resolution_m):
            raise UvilarError(
                f"the --around corridor was made for {around.block_m / SHARD_PX:g} m/px, not {resolution_m:g}"
            )
        if not around.blocks:
            raise UvilarError("the --around corridor holds no block; give poses and a --radius-m > 0")
        check_grid_size(_corridor_box(around), resolution_m, max_pixels)
    else:
        check_grid_size(clip_box_m or source.bounds(), resolution_m, max_pixels)
    if scheduler:
        _distributed()  # a missing extra is said before the source is read
    check_out_parent(out)
    key, key_desc = build_key(source, resolution_m, clip_box_m, around)
    inputs = [Path(str(source.describe()["path"]))] if source.describe().get("path") else []
    check_not_input(out, inputs)
    reused = reusable_store(out, key, force, inputs)
    if reused is not None:
        return BuildResult(out, True, time.perf_counter() - t_start, reused)
    partial = out.with_name(out.name + ".partial")
    check_not_input(partial, inputs, "--out (its build folder)")
    check_build_folder(partial)
    owner = lock.acquire(partial, f"--out {out}")
    try:
        reused = reusable_store(out, key, force, inputs)  # a build that held the lock until now made it
        if reused is not None:
            return BuildResult(out, True, time.perf_counter() - t_start, reused)
        job = _BuildJob(
            source,
            out,
            partial,
            owner,
            key,
            key_desc,
            resolution_m,
            clip_box_m,
            max_pixels,
            scheduler,
            quiet,
            t_start,
            around,
            None if scheduler else boot_id(),
        )
        try:
            state = json.loads(job.state_file.read_text())
        except (OSError, ValueError):
            state = {}
        # a build that syncs once at the end resumes only in the boot that wrote its files: after a power cut
        # (a new boot) its unsynced blocks and spill may be torn, so it starts afresh
        if not isinstance(state, dict) or state.get("build_key") != key or state.get("boot_id") != job.boot_id or force:
            clear_build_folder(partial)
        job.state_file.write_text(json.dumps({"build_key": key, "boot_id": job.boot_id}))
        with ExitStack() as stack:
            bound = len(around.blocks) if around is not None else _blocks_in(clip_box_m, resolution_m)
            pool = _Workers(stack, 1 if scheduler else workers, bound)
            return _build_in(job, pool)
    finally:
        lock.release(partial, owner)


def _corridor_box(corridor: Corridor) -> tuple[float, float, float, float]:
    """The box (CRS metres) of a corridor's blocks."""
    b = corridor.block_m
    rows = [r for r, _ in corridor.blocks]
    cols = [c for _, c in corridor.blocks]
    # inset by a millimetre: _block_span counts a box edge on a block boundary as the next block
    return (min(cols) * b, -(max(rows) + 1) * b + 1e-3, (max(cols) + 1) * b - 1e-3, -min(rows) * b)


def check_resolution_fits(box_m: tuple[float, float, float, float], resolution_m: float) -> None:
    """Refuse, before any work, a resolution so coarse that the map over ``box_m`` (CRS metres) spans
    fewer than ``MIN_MAP_PX`` pixels along its longer side (``--max-pixels`` bounds the fine side)."""
    x0, y0, x1, y1 = box_m
    side_m = max(x1 - x0, y1 - y0)
    if not (math.isfinite(side_m) and side_m > 0):
        return  # a map of one point: any resolution draws it
    if side_m / resolution_m < MIN_MAP_PX:
        raise UvilarError(
            f"--resolution {resolution_m:g} m/px is too coarse for the map's {(x1 - x0) / 1e3:.3g} km × "
            f"{(y1 - y0) / 1e3:.3g} km: it would be {side_m / resolution_m:.3g} px across; give at most "
            f"{side_m / MIN_MAP_PX:.3g} m/px (the map must be at least {MIN_MAP_PX} px across)"
        )


def check_grid_size(box_m: tuple[float, float, float, float], resolution_m: float, max_pixels: int) -> None:
    """Refuse, before any work, a grid over ``box_m`` (CRS metres) of more than ``max_pixels``."""
    rows_cols = _block_span(box_m, resolution_m)
    height, width = rows_cols[0] * SHARD_PX, rows_cols[1] * SHARD_PX
    if height * width > max_pixels:
        x0, y0, x1, y1 = box_m
        raise UvilarError(
            f"the map grid would be {width:,} × {height:,} px ({height * width / 1e9:.3g} gigapixels) for "
            f"{(x1 - x0) / 1e3:.3g} km × {(y1 - y0) / 1e3:.3g} km at --resolution {resolution_m:g} m/px, more "
            f"than --max-pixels {max_pixels:,}; choose a coarser --resolution or a smaller --bbox, or raise "
            "--max-pixels"
        )


def _block_span(box_m: tuple[float, float, float, float], resolution_m: float) -> tuple[int, int]:
    """(rows, cols) of blocks a box touches."""
    block_m = SHARD_PX * resolution_m
    x0, y0, x1, y1 = box_m
    return (
        math.floor(y1 / block_m) - math.floor(y0 / block_m) + 1,
        math.floor(x1 / block_m) - math.floor(x0 / block_m) + 1,
    )


def _blocks_in(clip_box_m: tuple[float, float, float, float] | None, resolution_m: float) -> int | None:
    """How many blocks the map box can touch (an upper bound); None without a box."""
    if clip_box_m is None:
        return None
    rows, cols = _block_span(clip_box_m, resolution_m)
    return rows * cols


class _Workers:
    """The rasterizing processes, no more than the blocks need. With a map box that bounds the
    block count they start at once and import while the parent reads the source; otherwise
    once the blocks are known. Spawned, not forked: the parent holds zarr's I/O thread."""

    def __init__(self, stack: ExitStack, workers: int, max_blocks: int | None) -> None:
        self._stack, self._workers, self.max_blocks = stack, workers, max_blocks
        self._pool: ProcessPoolExecutor | None = None
        if max_blocks is not None and min(workers, max_blocks) > 1:
            self._start(min(workers, max_blocks))

    def _start(self, n: int) -> ProcessPoolExecutor:
        # every worker at once, and killed on the way out of a failed build (uvilar.workers); then a no-op
        # task each, so that each starts importing this module while the parent reads
        pool = self._stack.enter_context(process_pool(n, WORKER_DIED))
        self._pool = pool
        try:
            for _ in range(n):
                pool.submit(warm_up)
        except BrokenProcessPool:
            raise UvilarError(WORKER_DIED) from None
        return pool

    def pool(self, num_tasks: int | None) -> ProcessPoolExecutor | None:
        """The pool for ``num_tasks`` tasks, None: as many as there are workers (None: work in
        this process)."""
        n = self._workers if num_tasks is None else min(self._workers, num_tasks)
        if self._pool is None and n > 1:
            self._start(n)
        return self._pool


@dataclass(frozen=True)
class _BuildJob:
    """One locked build of ``source`` into ``out``: what :func:`_build_in` and its steps read."""

    source: FeatureSource
    out: Path
    partial: Path  # the locked build folder, OUT.partial/
    owner: lock.Owner  # the lock on ``partial``, handed over to the finished store
    key: str  # the build key (:func:`build_key`) and what it hashes
    key_desc: dict[str, Any]
    resolution_m: float
    clip_box_m: tuple[float, float, float, float] | None
    max_pixels: int
    scheduler: str | None
    quiet: bool
    t_start: float  # time.perf_counter() when the build was asked for
    corridor: Corridor | None = None  # a corridor build's blocks (None: the whole map)
    # this machine's boot (:func:`boot_id`): the blocks are written plainly and the file system synced once
    # before the store takes its name; None (no boot id, or a Dask cluster's workers writing from other
    # machines): every file is fsynced as it is written
    boot_id: str | None = None
    seconds: dict[str, float] = field(default_factory=dict)  # CPU s per stage, summed over processes

    @property
    def durable(self) -> bool:
        """Whether each block's files are fsynced as written (else synced once, :func:`sync_filesystem`)."""
        return self.boot_id is None

    @property
    def state_file(self) -> Path:
        return self.partial / "build.json"

    @property
    def spill_dir(self) -> Path:
        return self.partial / "_spill"

    @property
    def done_dir(self) -> Path:
        return self.partial / "_done"


def _build_in(job: _BuildJob, workers: _Workers) -> BuildResult:
    """Spill (unless a resumed build already did), rasterize the unfinished blocks, finish."""
    summary = _spilled(job, workers)
    meta = _open_partial_store(job, summary)
    done_stats = _rasterize(job, summary, workers)
    for s in done_stats:
        for stage, sec in s.get("seconds", {}).items():
            job.seconds[stage] = job.seconds.get(stage, 0.0) + float(sec)
    return _finish(job, meta, _aggregate(done_stats, job.source, job.resolution_m, summary))


def _spilled(job: _BuildJob, workers: _Workers) -> dict[str, Any]:
    """The spill's summary: the one a resumed build wrote (in this spill format), else a new
    spill (its blocks to redo)."""
    summary_file = job.spill_dir / "summary.json"
    summary: dict[str, Any] | None = None
    if summary_file.exists():
        summary = json.loads(summary_file.read_text())
        if not isinstance(summary, dict) or summary.get("spill_format") != SPILL_FORMAT:
            summary = None  # written by an earlier uvilar: spill again
    if summary is None:
        if job.done_dir.exists():
            shutil.rmtree(job.done_dir)
        # geometry in the pool only when the map box bounds the block count; a source without a box (an OSM
        # file without bounds) spills in this process, and the pool starts once the blocks are known
        pool = None if job.scheduler or workers.max_blocks is None else workers.pool(workers.max_blocks)
        summary = _spill(
            job.source,
            job.spill_dir,
            job.resolution_m,
            SHARD_PX,
            job.clip_box_m,
            job.quiet,
            job.max_pixels,
            pool,
            job.seconds,
            job.corridor,
        )
    job.done_dir.mkdir(exist_ok=True)
    return summary


def _open_partial_store(job: _BuildJob, summary: dict[str, Any]) -> StoreMetadata:
    """The store's (incomplete) metadata; the arrays and metadata are created on the first run."""
    block_m = SHARD_PX * job.resolution_m
    grid = Grid(
        summary["col0"] * block_m,
        -summary["row0"] * block_m,
        job.resolution_m,
        summary["cols"] * SHARD_PX,
        summary["rows"] * SHARD_PX,
    )
    meta = StoreMetadata(
        crs=job.source.crs,
        grid=grid,
        classes=job.source.classes,
        source=job.source.describe(),
        builder_version=__version__,
        build_time="",
        options={
            "build_key": job.key,
            "resolution_m": job.resolution_m,
            "block_px": SHARD_PX,
            "clip_box_m": job.clip_box_m,
            "key": job.key_desc,
            **({"around": job.corridor.describe} if job.corridor is not None else {}),
        },
    )
    if not (job.partial / ARRAY_NAME).exists():
        group = zarr.open_group(str(job.partial), mode="a")
        create_level_arrays(group, len(job.source.classes), grid)
        write_metadata(group, meta)
    return meta


def _rasterize(job: _BuildJob, summary: dict[str, Any], workers: _Workers) -> list[dict[str, Any]]:
    """The stats of every block: the finished ones' from their markers, the others rasterized now."""
    tasks = []
    done_stats: list[dict[str, Any]] = []
    for row, col in summary["blocks"]:
        r, c = row - summary["row0"], col - summary["col0"]
        done_file = job.done_dir / f"{r}_{c}.json"
        if done_file.exists():
            done_stats.append(json.loads(done_file.read_text()))
            continue
        tasks.append(
            BlockTask(
                str(job.partial),
                str(job.spill_dir / block_name(row, col)),
                str(done_file),
                r,
                c,
                len(job.source.classes),
                SHARD_PX,
                job.durable,
            )
        )
    with tqdm(
        total=len(summary["blocks"]),
        initial=len(done_stats),
        desc="rasterize",
        unit=" block",
        disable=job.quiet,
        dynamic_ncols=True,
    ) as bar:
        pool = None if job.scheduler else workers.pool(len(tasks))
        done_stats.extend(_run_tasks(tasks, pool, job.scheduler, bar))
    return done_stats


def _finish(job: _BuildJob, meta: StoreMetadata, stats: dict[str, Any]) -> BuildResult:
    """Mark the store complete, drop the build's scratch and swap the store into place."""
    final = replace(meta, complete=True, stats=stats, build_time=datetime.now(UTC).isoformat(timespec="seconds"))
    shutil.rmtree(job.spill_dir)
    shutil.rmtree(job.done_dir)
    job.state_file.unlink()
    write_metadata(zarr.open_group(str(job.partial), mode="r+"), final)
    if not job.durable:  # every block's files and the metadata on the disk before the store takes its name
        sync_filesystem(job.partial)
    # out of the locked folder in one rename (no other build can start in it), unlocked, swapped in
    staged = job.out.with_name(f"{job.out.name}.ready-{os.getpid()}")
    os.replace(job.partial, staged)
    lock.release(staged, job.owner)
    move_into_place(staged, job.out)
    return BuildResult(job.out, False, time.perf_counter() - job.t_start, final, dict(job.seconds))


BOOT_ID_FILE = Path("/proc/sys/kernel/random/boot_id")


def boot_id() -> str | None:
    """This machine's boot (Linux's random boot id), None where there is none: files written without an
    fsync survive a killed process, but only a sync makes them survive a power cut (a new boot)."""
    try:
        text = BOOT_ID_FILE.read_text().strip()
    except OSError:
        return None
    return text or None


def sync_filesystem(path: Path) -> None:
    """Flush every file written to the file system that holds ``path`` to the disk: one ``syncfs`` (Linux),
    else ``sync``: what a thousand fsyncs of a build's files would do, in one wait."""
    fd = os.open(path, os.O_RDONLY)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.syncfs(fd) == 0:
            return
    except (OSError, AttributeError):
        pass
    finally:
        os.close(fd)
    os.sync()


def _aggregate(
    done: Iterable[dict[str, Any]], source: FeatureSource, resolution_m: float, summary: dict[str, Any]
) -> dict[str, Any]:
    names = [c.name for c in source.classes]
    pixels = np.zeros(len(names), np.int64)
    coverage = np.zeros(len(names), np.float64)
    shards = 0
    written: list[list[int]] = []
    for s in done:
        pixels += np.asarray(s["pixels"], np.int64)
        coverage += np.asarray(s["coverage"], np.float64)
        shards += int(s["written"])
        if s["written"]:
            written.append([int(s["row"]), int(s["col"])])
    px_area = resolution_m**2
    kept: dict[str, Any] = {}
    if "coverage" in summary:  # a corridor build: the blocks it built (store rows, cols); crops stay inside
        kept["coverage_blocks"] = sorted([r - summary["row0"], c - summary["col0"]] for r, c in summary["coverage"])
    return {
        **kept,
        "features": summary["features"],
        "features_per_class": {names[int(k)]: v for k, v in summary["features_per_class"].items()},
        "shards_written": shards,
        "shards": sorted(written),  # (row, col) of every block written: any other is empty
        "blocks_total": summary["rows"] * summary["cols"],
        "area_m2_per_class": {n: round(float(a) * px_area, 2) for n, a in zip(names, coverage, strict=True)},
        "pixels_per_class": {n: int(p) for n, p in zip(names, pixels, strict=True)},
    }


# --- corridor builds: the poses a store is built around (maps build --around) ----------------------

MAX_AROUND_POSES = 10_000_000


def around_poses(path: str | Path, crs: str) -> tuple[np.ndarray[Any, np.dtype[np.float64]], dict[str, Any]]:
    """The (x, y) positions (float[N, 2], metres in ``crs``) of ``--around PATH``, and its record.

    ``PATH`` is a sample set folder (every sample's ground-truth pose and prior, moved from its store's
    CRS into ``crs``), a KITTI raw folder (a drive, a date or the root: every ``oxts/data/*.txt``
    packet's lat, lon under it), an Argoverse 2 log folder (or a split folder or the root holding logs:
    every ``city_SE3_egovehicle.feather`` pose, from the log's city frame) or a CSV file with a header row
    and the columns ``lon,lat`` (WGS84 degrees) or ``x,y`` (metres in ``crs``, e.g. the ``--crs`` given);
    other columns are ignored. Anything else, or no position, is a one-line :class:`UvilarError`.
    """
    from uvilar.io import file_sha256, short

    p = Path(path)
    if p.is_dir() and not (p / "manifest.json").exists() and next(p.glob("**/oxts/data/*.txt"), None) is not None:
        xy, where = _kitti_positions(p, crs)
        record: dict[str, Any] = {"kind": "kitti_oxts", "path": str(p.resolve())}
    elif p.is_dir() and not (p / "manifest.json").exists() and _av2_pose_tables(p):
        xy, where = _av2_positions(p, crs)
        record = {"kind": "av2_logs", "path": str(p.resolve())}
    elif p.is_dir():
        xy, where = _set_positions(p, crs)
        record = {"kind": "sample_set", "path": str(p.resolve())}
    else:
        xy, where = _csv_positions(p, crs)
        record = {"kind": "csv", "path": str(p.resolve()), "sha256": file_sha256(p)}
    if not len(xy):
        raise UvilarError(f"--around {short(p)} holds no poses; give a sample set or a CSV with lon,lat or x,y rows")
    if not np.all(np.isfinite(xy)):
        raise UvilarError(f"--around {short(p)}: {where} has positions that are not finite numbers; fix them")
    record["poses"] = len(xy)
    return xy, record


def _set_positions(p: Path, crs: str) -> tuple[np.ndarray[Any, np.dtype[np.float64]], str]:
    from uvilar.datasets.samples import read_sample_set
    from uvilar.io import short
    from uvilar.proj import transform_xy, transformer

    if not (p / "manifest.json").is_file():
        raise UvilarError(
            f"--around {short(p)} is a folder without a manifest.json, not a sample set; give a set folder or a CSV"
        )
    ss = read_sample_set(p, allow_remote=True)
    store_crs = {k: v.get("crs") for k, v in ss.manifest["stores"].items()}
    by_crs: dict[str, list[list[float]]] = {}
    for s in ss.samples:
        src = store_crs.get(s.store)
        if not isinstance(src, str):
            raise UvilarError(f"--around {short(p)}: store {s.store!r} records no CRS; prepare the set again")
        pts = by_crs.setdefault(src, [])
        pts.append([float(s.prior_pose[0]), float(s.prior_pose[1])])
        if s.frame.has_gt:
            pts.append([float(s.frame.pose[0]), float(s.frame.pose[1])])
    parts = []
    for src, pts in by_crs.items():
        a = np.asarray(pts, dtype=np.float64)
        if src != crs:
            x, y = transform_xy(transformer(src, crs), a[:, 0], a[:, 1])
            a = np.stack([x, y], axis=1)
        parts.append(a)
    return (np.concatenate(parts) if parts else np.zeros((0, 2))), "the set"


def _av2_pose_tables(p: Path) -> list[Path]:
    """The ``city_SE3_egovehicle.feather`` of an Argoverse 2 log folder, a split folder or the dataset root."""
    from uvilar.datasets.av2 import POSE_FILE

    return sorted(p.glob(POSE_FILE)) or sorted(p.glob(f"*/{POSE_FILE}")) or sorted(p.glob(f"*/*/{POSE_FILE}"))


def _av2_positions(p: Path, crs: str) -> tuple[np.ndarray[Any, np.dtype[np.float64]], str]:
    """Every ego pose of the AV2 logs under ``p``, from each log's city frame into ``crs``."""
    from uvilar.datasets.av2 import PoseTable, log_city
    from uvilar.io import short
    from uvilar.maps.av2 import city_crs
    from uvilar.proj import transform_xy, transformer

    parts, n = [], 0
    for table in _av2_pose_tables(p):
        xyz = PoseTable.read(table).translations_m
        n += len(xyz)
        if n > MAX_AROUND_POSES:
            raise UvilarError(f"--around {short(p)} has more than {MAX_AROUND_POSES:,} AV2 poses; name fewer logs")
        src = city_crs(log_city(table.parent))
        x, y = (xyz[:, 0], xyz[:, 1]) if src == crs else transform_xy(transformer(src, crs), xyz[:, 0], xyz[:, 1])
        parts.append(np.stack([np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)], axis=1))
    return (np.concatenate(parts) if parts else np.zeros((0, 2))), "its AV2 pose tables"


def _kitti_positions(p: Path, crs: str) -> tuple[np.ndarray[Any, np.dtype[np.float64]], str]:
    from uvilar.datasets.kitti import read_oxts
    from uvilar.io import short
    from uvilar.proj import transform_xy, transformer

    lonlat = []
    for n, packet in enumerate(sorted(p.glob("**/oxts/data/*.txt"))):
        if n >= MAX_AROUND_POSES:
            raise UvilarError(f"--around {short(p)} has more than {MAX_AROUND_POSES:,} OXTS packets; name one drive")
        values = read_oxts(packet)
        if values is not None and np.isfinite(values[:2]).all():  # malformed packets are skipped, as prepare does
            lonlat.append((values[1], values[0]))
    if not lonlat:
        return np.zeros((0, 2)), "its OXTS packets"
    a = np.asarray(lonlat, dtype=np.float64)
    x, y = transform_xy(transformer("EPSG:4326", crs), a[:, 0], a[:, 1])
    return np.stack([x, y], axis=1), "its OXTS packets"


def _csv_positions(p: Path, crs: str) -> tuple[np.ndarray[Any, np.dtype[np.float64]], str]:
    import csv
    import io

    from uvilar.io import read_input_text, short
    from uvilar.proj import transform_xy, transformer

    text = read_input_text(p, "table", "--around file")
    rows = csv.reader(io.StringIO(text))
    header = [h.strip().lower() for h in next(rows, [])]
    if "lon" in header and "lat" in header:
        ia, ib, geographic = header.index("lon"), header.index("lat"), True
    elif "x" in header and "y" in header:
        ia, ib, geographic = header.index("x"), header.index("y"), False
    elif "x_m" in header and "y_m" in header:
        ia, ib, geographic = header.index("x_m"), header.index("y_m"), False
    else:
        raise UvilarError(
            f"--around {short(p)} is neither a sample set nor a CSV with a header naming lon,lat or x,y columns "
            f"(its first row: {short(','.join(header), 80)}); add the header"
        )
    pts: list[tuple[float, float]] = []
    for n, row in enumerate(rows, start=2):
        if not row or all(not v.strip() for v in row):
            continue
        if len(pts) >= MAX_AROUND_POSES:
            raise UvilarError(f"--around {short(p)} has more than {MAX_AROUND_POSES:,} poses; thin it out")
        try:
            pts.append((float(row[ia]), float(row[ib])))
        except (ValueError, IndexError):
            raise UvilarError(
                f"--around {short(p)} line {n}: {short(','.join(row), 80)} has no number in column "
                f"{header[ia]!r} or {header[ib]!r}; fix the line"
            ) from None
    xy = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(xy)):
        raise UvilarError(f"--around {short(p)} has positions that are not finite numbers (nan, inf); fix them")
    if geographic and len(xy):
        lon, lat = xy[:, 0], xy[:, 1]
        if not (np.all(np.abs(lon) <= 180) and np.all(np.abs(lat) <= 90)):
            raise UvilarError(f"--around {short(p)}: lon,lat values outside ±180, ±90 degrees; give WGS84 degrees")
        x, y = transform_xy(transformer("EPSG:4326", crs), lon, lat)
        xy = np.stack([x, y], axis=1)
    return xy, f"line 2 onwards of {short(p)}"


def corridor_around(path: str | Path, radius_m: float, crs: str, resolution_m: float) -> Corridor:
    """The :class:`Corridor` of a store in ``crs`` at ``resolution_m``: the blocks within ``radius_m`` of
    the poses of ``--around PATH`` (:func:`around_poses`)."""
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise UvilarError(f"--radius-m must be a finite number of metres > 0, got {radius_m}")
    xy, record = around_poses(path, crs)
    corridor = Corridor.around(xy, radius_m, SHARD_PX * resolution_m, {**record, "radius_m": radius_m})
    return replace(corridor, crs=crs)
