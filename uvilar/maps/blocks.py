"""The work of a map build that runs in worker processes: cut features into blocks, rasterize a block.

Module-level functions (picklable by name) that import no zarr (:mod:`uvilar.maps` loads its
store reader lazily), so that a spawned worker starts in a fraction of the builder's import time:
:func:`spill_raw` (the geometry stage of one batch), :func:`rasterize_block` (draw, pyramid and
encode one block, class by class), :func:`die_with_parent` (every worker's initializer).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uvilar.io import write_text_atomic
from uvilar.maps.raster import DrawRecord, render_plane
from uvilar.maps.shards import CHUNK_PX, OVERVIEW_FACTOR, BlockWriter
from uvilar.maps.spill import SpilledBatch, SpillSettings, read_block, spill_batch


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


def rasterize_block(task: BlockTask) -> dict[str, Any]:
    """Render one block from its spill file and write it as one shard of every pyramid level
    (area-averaged 2×, 4×, 8× from the plane in memory: no second pass). Returns its stats,
    with the seconds of each stage (``STAGES``).

    Class by class (records keep their order within a class, all a class's drawing depends on),
    so that one class plane is held at a time. What is non-empty is known from drawing (each
    class's drawn box and chunks), never found by scanning: the pyramid, the encoder and the
    pixel counts touch only those."""
    by_class: dict[int, list[DrawRecord]] = {}
    for rec in read_block(Path(task.spill_file)):
        by_class.setdefault(rec.class_index, []).append(rec)
    pixels = np.zeros(task.num_classes, np.int64)
    coverage = np.zeros(task.num_classes, np.float64)
    writer = BlockWriter(task.num_classes)
    raster = 0.0
    for k in sorted(by_class):
        t = time.thread_time()
        plane, box, cells = render_plane(by_class.pop(k), task.block_px, CHUNK_PX)
        raster += time.thread_time() - t
        if box[0] >= box[1]:
            continue
        levels = writer.add(k, plane, box, cells)
        r0, r1, c0, c1 = box
        pixels[k] = np.count_nonzero(plane[r0:r1, c0:c1])
        # area from the 8× box averages: exact up to their rounding, 64× less to add
        coverage[k] = float(levels[OVERVIEW_FACTOR].sum(dtype=np.uint64)) * OVERVIEW_FACTOR**2 / 255.0
    written = writer.write(task.store_path, task.row, task.col)
    seconds = {"raster": raster, **writer.seconds}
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
    write_text_atomic(task.done_file, json.dumps(stats))
    return stats


def spill_raw(raw: Any, settings: SpillSettings) -> tuple[SpilledBatch, float]:
    """Project a batch of raw features and cut it into blocks (the geometry stage, in a worker)."""
    t = time.thread_time()
    return spill_batch(raw.features(), settings), time.thread_time() - t


PARENT_POLL_S = 0.5


def die_with_parent(parent_pid: int) -> None:
    """A worker's initializer: end this process when its parent ends, however it ends (SIGTERM,
    SIGINT, SIGKILL), so that no worker (and no resource tracker kept alive by one) outlives a
    build. Linux delivers SIGKILL at once (``PR_SET_PDEATHSIG``); everywhere a daemon thread also
    watches the parent id (an orphan is re-parented)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent ended before the line above
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="uvilar-parent-watch", daemon=True).start()


def warm_up() -> None:
    """A no-op task: starting it makes a worker import this module while the parent spills."""
