"""Shard and chunk bytes of the tile store's arrays, per the zarr v3 spec, checked as read.

zarr-python's generic read/write path dominates build and crop time for this store's
fixed layout (~150–230 ms to write a shard, ~5 ms to read one 512² square of all
classes), so the hot paths encode and decode the bytes directly, with the codecs zarr
records in ``zarr.json``: inner chunks ``bytes`` + ``zstd`` (with its frame checksum); shard index ``bytes(little)``
+ ``crc32c`` at the end; absent chunks are all zero. Everything else — creating arrays,
metadata, any other reader — is zarr itself, and the tests check that zarr reads these
bytes back exactly.

The reader trusts nothing it has not checked: :func:`fast_layout_problem` compares an
array's ``zarr.json`` with the one layout this module decodes (a store re-encoded by
another zarr tool is read through zarr instead), and every shard index is verified
against its crc32c before an offset in it is used; a mismatch is a :class:`UvilarError`
naming the file, never a silently empty or wrong map.
"""

from __future__ import annotations

import functools
import json
import os
import stat
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, BinaryIO

import cv2
import google_crc32c
import numpy as np
from numpy.typing import NDArray

from uvilar.errors import UvilarError
from uvilar.io import read_input_text, write_bytes_atomic
from uvilar.maps.raster import Box

CHUNK_PX = 512
SHARD_PX = 2048
OVERVIEW_FACTOR = 8
ARRAY_NAME = "coverage"
OVERVIEW_NAME = "overview"
# sharded pyramid levels (factor → array); the 8× overview is a plain chunked array
LEVEL_FACTORS = (1, 2, 4)
_EMPTY = np.iinfo(np.uint64).max


def level_array_name(factor: int) -> str:
    """Array of the level area-averaged ``factor``×: coverage, coverage_2x, coverage_4x, overview."""
    if factor == 1:
        return ARRAY_NAME
    if factor == OVERVIEW_FACTOR:
        return OVERVIEW_NAME
    return f"{ARRAY_NAME}_{factor}x"


def level_shard_px(factor: int) -> int:
    """Side of a level's shard: one build block (``SHARD_PX`` at full resolution) reduced."""
    return SHARD_PX // factor


def reduce_block(
    block: NDArray[np.uint8], classes: Sequence[int] | None = None, factor: int = OVERVIEW_FACTOR
) -> NDArray[np.uint8]:
    """Area-average a coverage block uint8[C, H, W] by ``factor`` (H, W multiples of it).

    ``classes``: the only channels that may be non-zero (the others are skipped)."""
    c, h, w = block.shape
    out = np.zeros((c, h // factor, w // factor), np.uint8)
    for k in range(c) if classes is None else classes:
        out[k] = _reduce(block[k], factor)
    return out


def _reduce(plane: NDArray[np.uint8], factor: int) -> NDArray[np.uint8]:
    # cv2's INTER_AREA at an integer factor is the exact box average of each output pixel's
    # factor × factor input pixels (rounded), whatever surrounds them
    h, w = plane.shape
    return np.asarray(cv2.resize(plane, (w // factor, h // factor), interpolation=cv2.INTER_AREA), np.uint8)


def aligned_box(box: Box, step: int, size_px: int) -> Box:
    """``box`` (r0, r1, c0, c1) grown outward to multiples of ``step``, within [0, size_px)."""
    r0, r1, c0, c1 = box
    if r0 >= r1 or c0 >= c1:
        return (0, 0, 0, 0)
    return (
        r0 // step * step,
        min(size_px, -(-r1 // step) * step),
        c0 // step * step,
        min(size_px, -(-c1 // step) * step),
    )


def plane_pyramid(plane: NDArray[np.uint8], box: Box | None = None) -> dict[int, NDArray[np.uint8]]:
    """One class plane uint8[H, W] of a block and its 2×, 4× and 8× area averages, {factor: plane}.

    Each level is reduced 2× from the one before (the work shrinks 4× per level); a 2×2 mean
    of 2×2 means is the 4×4 mean, up to uint8 rounding at each step (≤ 1/2 level). ``box``
    (r0, r1, c0, c1): the plane is 0 outside it (e.g. what
    :func:`uvilar.maps.raster.render_block_boxes` drew): only the box, grown to multiples of 8,
    is reduced, which gives exactly the levels of the whole plane.
    """
    h, w = plane.shape
    r0, r1, c0, c1 = (0, h, 0, w) if box is None else aligned_box(box, OVERVIEW_FACTOR, max(h, w))
    levels = {1: plane}
    current: NDArray[np.uint8] = plane[r0:r1, c0:c1]
    for factor in (2, 4, OVERVIEW_FACTOR):
        out = np.zeros((h // factor, w // factor), np.uint8)
        if r0 < r1 and c0 < c1:
            current = _reduce(current, 2)
            out[r0 // factor : r1 // factor, c0 // factor : c1 // factor] = current
        levels[factor] = out
    return levels


def block_pyramid(block: NDArray[np.uint8], classes: Sequence[int] | None = None) -> dict[int, NDArray[np.uint8]]:
    """One build block and its 2×, 4× and 8× area averages, {factor: uint8[C, H/f, W/f]}
    (:func:`plane_pyramid` of each class). ``classes``: the only channels that may be non-zero."""
    c, h, w = block.shape
    levels = {1: block}
    for factor in (2, 4, OVERVIEW_FACTOR):
        levels[factor] = np.zeros((c, h // factor, w // factor), np.uint8)
    for k in range(c) if classes is None else classes:
        for factor, plane in plane_pyramid(block[k]).items():
            if factor != 1:
                levels[factor][k] = plane
    return levels


def level_cells(cells: NDArray[np.bool_], factor: int) -> NDArray[np.bool_]:
    """A plane's touched inner chunks (bool [n, n], full resolution) on level ``factor``: each
    of its chunks covers ``factor`` × ``factor`` full-resolution chunks."""
    n = cells.shape[0]
    pooled: NDArray[np.bool_] = cells.reshape(n // factor, factor, n // factor, factor).any(axis=(1, 3))
    return pooled


class ShardEncoder:
    """One shard's zarr v3 sharding bytes (see the module docstring), built class by class.

    ``add(k, plane, cells)`` encodes the inner chunks of class ``k``'s plane that ``cells``
    (bool [n, n]; default all) says may be non-zero; an all-zero chunk is recognised by its
    compressed bytes (zstd of zeros is one constant) and left out, so no chunk is scanned for
    emptiness. ``finish()`` → the shard's bytes, or None if every chunk was empty.
    """

    def __init__(self, num_classes: int, shard_px: int) -> None:
        if shard_px % CHUNK_PX:
            raise ValueError(f"a shard is a multiple of {CHUNK_PX} px, got {shard_px}")
        self.shard_px = shard_px
        self.n = shard_px // CHUNK_PX
        self.index = np.full((num_classes, self.n, self.n, 2), _EMPTY, dtype="<u8")
        self.parts: list[bytes] = []
        self.offset = 0
        self._zstd = _zstd()
        self._empty = _empty_chunk()

    def add(self, k: int, plane: NDArray[np.uint8], cells: NDArray[np.bool_] | None = None) -> None:
        if plane.shape != (self.shard_px, self.shard_px):
            raise ValueError(f"a shard is {self.shard_px}×{self.shard_px} px, got {plane.shape[0]}×{plane.shape[1]}")
        todo = np.ones((self.n, self.n), np.bool_) if cells is None else cells
        for i, j in zip(*np.nonzero(todo), strict=True):
            tile = plane[i * CHUNK_PX : (i + 1) * CHUNK_PX, j * CHUNK_PX : (j + 1) * CHUNK_PX]
            data = self._zstd.encode(np.ascontiguousarray(tile))
            if data == self._empty:
                continue
            self.index[k, i, j] = (self.offset, len(data))
            self.parts.append(data)
            self.offset += len(data)

    def finish(self) -> bytes | None:
        if not self.parts:
            return None
        index_bytes = self.index.tobytes()
        return b"".join(self.parts) + index_bytes + _crc32c(index_bytes)


def encode_shard(
    block: NDArray[np.uint8], classes: Sequence[int] | None = None, shard_px: int = SHARD_PX
) -> bytes | None:
    """Encode one full shard uint8[C, shard_px, shard_px] as zarr v3 sharding bytes.

    Equivalent to ``array[:, rows, cols] = block`` (see the module docstring), ~5× faster.
    Returns None for an all-zero block. ``classes``: the only channels that may be non-zero.
    """
    c, h, w = block.shape
    if (h, w) != (shard_px, shard_px):
        raise ValueError(f"a shard is {shard_px}×{shard_px} px (a multiple of {CHUNK_PX}), got {h}×{w}")
    encoder = ShardEncoder(c, shard_px)
    for k in range(c) if classes is None else classes:
        encoder.add(k, block[k])
    return encoder.finish()


@functools.cache
def _empty_chunk() -> bytes:
    """The chunk codec's bytes of an all-zero inner chunk (never written: absent means 0)."""
    data: bytes = _zstd().encode(np.zeros((CHUNK_PX, CHUNK_PX), np.uint8))
    return data


def _crc32c(data: bytes) -> bytes:
    result: bytes = np.uint32(google_crc32c.value(data)).astype("<u4").tobytes()
    return result


def _zstd() -> Any:
    from numcodecs import Zstd

    # the frame checksum (xxhash64, ~free) lets any reader detect a corrupt chunk (format 2);
    # decoding reads frames with or without one (format 1 wrote none)
    return Zstd(level=1, checksum=True)


def chunk_path(store_path: str | Path, array: str, row: int, col: int) -> Path:
    """File of chunk (or shard) (·, row, col) of an array, zarr v3 default key encoding."""
    return Path(store_path) / array / "c" / "0" / str(row) / str(col)


def write_shard(
    store_path: str | Path,
    row: int,
    col: int,
    block: NDArray[np.uint8],
    classes: Sequence[int] | None = None,
    factor: int = 1,
) -> bool:
    """Write shard (row, col) of a local store's level ``factor`` atomically; False if empty."""
    data = encode_shard(block, classes, level_shard_px(factor))
    if data is None:
        return False
    write_bytes_atomic(chunk_path(store_path, level_array_name(factor), row, col), data)
    return True


def write_overview_chunk(
    store_path: str | Path, row: int, col: int, overview: NDArray[np.uint8], durable: bool = True
) -> None:
    """Write chunk (row, col) of a local store's overview (uint8[C, 256, 256]) (:func:`write_chunk_file`).

    A plain zarr v3 chunk of this array's codecs (``bytes`` + ``zstd(level=1, checksum)``).
    """
    n = SHARD_PX // OVERVIEW_FACTOR
    if overview.shape[1:] != (n, n):
        raise ValueError(f"an overview chunk is {n}×{n} px, got {overview.shape[1:]}")
    data = _zstd().encode(np.ascontiguousarray(overview))
    write_chunk_file(chunk_path(store_path, OVERVIEW_NAME, row, col), data, durable)


def write_chunk_file(path: Path, data: bytes, durable: bool = True) -> None:
    """Write one shard (or chunk) file of a store being built.

    ``durable``: atomically and fsynced (:func:`uvilar.io.write_bytes_atomic`), for a store written
    without a later sync. Otherwise one plain write: a build's blocks land in its ``OUT.partial/``
    folder, a block counts as finished only once its marker follows its files (a killed writer's
    block is written again, whole), and the build syncs the file system once before the store takes
    its name (:mod:`uvilar.maps.build`): one fsync per file made the build wait on the disk ~1,000 times.
    """
    if durable:
        write_bytes_atomic(path, data)
        return
    try:
        f = open(path, "wb")  # closed below; the folder is made on the first miss only
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path, "wb")
    with f:
        f.write(data)


class BlockWriter:
    """One build block's pyramid, encoded class by class and written as one shard of every level
    and one overview chunk: a block never holds more than one class plane at full resolution.

    ``add(k, plane, box, cells)``: class ``k``'s plane uint8[SHARD_PX, SHARD_PX], zero outside
    ``box`` and the inner chunks ``cells`` (:class:`uvilar.maps.raster.Drawn`); returns its levels.
    ``write(store_path, row, col, durable)`` → False (nothing written) if the block is empty.
    """

    def __init__(self, num_classes: int) -> None:
        self.encoders = {f: ShardEncoder(num_classes, level_shard_px(f)) for f in LEVEL_FACTORS}
        n = SHARD_PX // OVERVIEW_FACTOR
        self.overview = np.zeros((num_classes, n, n), np.uint8)
        self.seconds = {"pyramid": 0.0, "encode": 0.0}

    def add(
        self, k: int, plane: NDArray[np.uint8], box: Box | None = None, cells: NDArray[np.bool_] | None = None
    ) -> dict[int, NDArray[np.uint8]]:
        t = time.thread_time()
        levels = plane_pyramid(plane, box)
        self.overview[k] = levels[OVERVIEW_FACTOR]
        t1 = time.thread_time()
        for f, encoder in self.encoders.items():
            encoder.add(k, levels[f], None if cells is None else level_cells(cells, f))
        self.seconds["pyramid"] += t1 - t
        self.seconds["encode"] += time.thread_time() - t1
        return levels

    def write(self, store_path: str | Path, row: int, col: int, durable: bool = True) -> bool:
        """Write the block's files (:func:`write_chunk_file`, ``durable`` or not); False if it is empty."""
        t = time.thread_time()
        shards = {f: e.finish() for f, e in self.encoders.items()}
        written = shards[1] is not None
        if written:
            for f, data in shards.items():
                if data is not None:
                    write_chunk_file(chunk_path(store_path, level_array_name(f), row, col), data, durable)
            write_overview_chunk(store_path, row, col, self.overview, durable)
        self.seconds["encode"] += time.thread_time() - t
        return written


def write_block_levels(
    store_path: str | Path,
    row: int,
    col: int,
    levels: dict[int, NDArray[np.uint8]],
    classes: Sequence[int] | None = None,
) -> bool:
    """Write one block's pyramid (:func:`block_pyramid`): its shard of every sharded level and
    its overview chunk. False (nothing written) for an empty block."""
    if not write_shard(store_path, row, col, levels[1], classes):
        return False
    for factor in LEVEL_FACTORS[1:]:
        write_shard(store_path, row, col, levels[factor], classes, factor)
    write_overview_chunk(store_path, row, col, levels[OVERVIEW_FACTOR])
    return True


# --- reading --------------------------------------------------------------------------
def fast_layout_problem(array_dir: Path, num_classes: int, shard_px: int) -> str | None:
    """Why the fast reader cannot decode this array (a reason), or None if it can.

    The fast path decodes exactly: uint8, fill 0, shards ``[C, shard_px, shard_px]`` with
    the default ``c/…`` key encoding, ``sharding_indexed`` of inner chunks
    ``[1, CHUNK_PX, CHUNK_PX]`` coded ``bytes`` + ``zstd``, index ``bytes(little)`` +
    ``crc32c`` at the end, no storage transformers.
    """
    try:
        meta = json.loads(read_input_text(array_dir / "zarr.json", "json", "array metadata"))
    except (UvilarError, json.JSONDecodeError, RecursionError) as e:
        return f"cannot read {array_dir / 'zarr.json'}: {e}"
    if not isinstance(meta, dict):
        return f"{array_dir / 'zarr.json'} is not a JSON object"

    def config(codec: Any) -> dict[str, Any]:
        return codec.get("configuration") or {} if isinstance(codec, dict) else {}

    def name(codec: Any) -> Any:
        return codec.get("name") if isinstance(codec, dict) else codec

    expected = {
        "zarr_format": 3,
        "data_type": "uint8",
        "fill_value": 0,
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [num_classes, shard_px, shard_px]}},
    }
    for key, value in expected.items():
        if meta.get(key) != value:
            return f"{key} is {meta.get(key)!r}, not {value!r}"
    keys = meta.get("chunk_key_encoding", {})
    if keys.get("name") != "default" or config(keys).get("separator", "/") != "/":
        return f"chunk_key_encoding {keys!r} is not the default with '/'"
    if meta.get("storage_transformers"):
        return f"storage transformers {meta['storage_transformers']!r}"
    codecs = meta.get("codecs", [])
    if len(codecs) != 1 or name(codecs[0]) != "sharding_indexed":
        return f"codecs {[name(c) for c in codecs]} are not one sharding_indexed codec"
    sharding = config(codecs[0])
    if sharding.get("chunk_shape") != [1, CHUNK_PX, CHUNK_PX]:
        return f"inner chunks {sharding.get('chunk_shape')} are not [1, {CHUNK_PX}, {CHUNK_PX}]"
    inner = sharding.get("codecs", [])
    if [name(c) for c in inner] != ["bytes", "zstd"]:
        return f"inner codecs {[name(c) for c in inner]} are not ['bytes', 'zstd']"
    index = sharding.get("index_codecs", [])
    if [name(c) for c in index] != ["bytes", "crc32c"] or config(index[0]).get("endian", "little") != "little":
        return f"index codecs {index!r} are not bytes(little) + crc32c"
    if sharding.get("index_location", "end") != "end":
        return f"shard index at the {sharding.get('index_location')!r}, not the end"
    return None


class CorruptShardError(UvilarError):
    """A shard file whose bytes do not match what its index or codecs say."""


def _corrupt(path: Path, what: str) -> CorruptShardError:
    return CorruptShardError(
        f"tile-store shard {path} is corrupt ({what}); rebuild the store with "
        "`uvilar maps build --force` (or restore this file from a good copy)"
    )


def missing_shard(path: Path) -> CorruptShardError:
    """The error for a shard (or chunk) file the store's metadata lists but the disk lacks."""
    return CorruptShardError(
        f"tile-store shard {path} is missing, though the store's metadata lists it as written; rebuild "
        "the store with `uvilar maps build --force` (or restore this file from a good copy)"
    )


def _open_shard(path: Path, num_classes: int, shard_px: int) -> BinaryIO | None:
    """A shard file opened for reading (None if absent): only a regular file, opened without
    blocking (a FIFO in a shared store must not hang a reader), of at most the bytes a shard of
    this size can take."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        return None
    except OSError as e:
        raise _corrupt(path, f"it cannot be read: {e.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise not_regular_shard(path)
        n = shard_px // CHUNK_PX
        # every inner chunk compressed no worse than zstd's bound, plus the index and its checksum
        limit = num_classes * n * n * (CHUNK_PX * CHUNK_PX + 64 * 1024 + 16) + 4
        if st.st_size > limit:
            raise _corrupt(path, f"{st.st_size:,} bytes, more than a shard of its size can hold ({limit:,})")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def not_regular_shard(path: Path) -> CorruptShardError:
    """The error for a shard (or chunk) file that is not a regular file (a FIFO, a device, a folder)."""
    return _corrupt(path, "it is not a regular file")


def read_shard_index(path: Path, num_classes: int, shard_px: int) -> NDArray[np.uint64] | None:
    """The verified index of a shard file: uint64[C, n, n, 2] (offset, nbytes); None if absent.

    Raises :class:`CorruptShardError` if the file is too short, the crc32c of its index
    does not match, or an index entry points outside the file.
    """
    n = shard_px // CHUNK_PX
    index_nbytes = num_classes * n * n * 16
    f = _open_shard(path, num_classes, shard_px)
    if f is None:
        return None
    with f:
        size = f.seek(0, 2)
        if size < index_nbytes + 4:
            raise _corrupt(path, f"{size} bytes, shorter than its {index_nbytes + 4}-byte index")
        f.seek(size - index_nbytes - 4)
        raw = f.read(index_nbytes + 4)
    index_bytes, crc = raw[:index_nbytes], raw[index_nbytes:]
    if _crc32c(index_bytes) != crc:
        raise _corrupt(path, "the crc32c checksum of its index does not match")
    index = np.frombuffer(index_bytes, "<u8").reshape(num_classes, n, n, 2)
    used = index[..., 0] != _EMPTY
    if used.any() and int((index[..., 0][used] + index[..., 1][used]).max()) > size - index_nbytes - 4:
        raise _corrupt(path, "its index points past the chunk data")
    return index


def read_planes(path: Path, index: NDArray[np.uint64], i: int, j: int) -> dict[int, NDArray[np.uint8]]:
    """The non-empty class planes uint8[CHUNK_PX, CHUNK_PX] of inner chunk square (i, j) of a
    shard, given its verified index."""
    entries = index[:, i, j]
    wanted = np.flatnonzero(entries[:, 0] != _EMPTY)
    if not len(wanted):
        return {}
    planes = {}
    zstd = _zstd()
    f = _open_shard(path, len(index), CHUNK_PX * index.shape[1])
    if f is None:
        raise missing_shard(path)
    with f:
        for k in wanted:
            offset, nbytes = entries[k]
            f.seek(int(offset))
            try:
                data = zstd.decode(f.read(int(nbytes)))
            except Exception as e:  # numcodecs raises RuntimeError/ValueError by version
                raise _corrupt(path, f"chunk of class {k} does not decode as zstd: {e}") from None
            if len(data) != CHUNK_PX * CHUNK_PX:
                raise _corrupt(path, f"chunk of class {k} decodes to {len(data)} bytes, not {CHUNK_PX}²")
            planes[int(k)] = np.frombuffer(data, np.uint8).reshape(CHUNK_PX, CHUNK_PX)
    return planes
