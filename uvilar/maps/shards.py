"""Shard and chunk bytes of the tile store, per the zarr v3 spec.

zarr-python's generic read/write path dominates build and crop time for this store's
fixed layout (~150–230 ms to write a shard, ~5 ms to read one 512² square of all
classes), so the hot paths encode and decode the bytes directly, with the same codecs
zarr records in ``zarr.json`` (inner chunks ``bytes`` + ``zstd(level=1)``; shard index
``bytes(little)`` + ``crc32c`` at the end; absent chunks = all zero). Everything else
— creating arrays, metadata, any other reader — is zarr itself, and the tests check that
zarr reads these bytes back exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import google_crc32c
import numpy as np
from numpy.typing import NDArray

CHUNK_PX = 512
SHARD_PX = 2048
OVERVIEW_FACTOR = 8
ARRAY_NAME = "coverage"
OVERVIEW_NAME = "overview"


def reduce_block(block: NDArray[np.uint8], classes: Sequence[int] | None = None) -> NDArray[np.uint8]:
    """Area-average a coverage block uint8[C, H, W] by OVERVIEW_FACTOR (H, W multiples of it).

    ``classes``: the only channels that may be non-zero (the others are skipped)."""
    c, h, w = block.shape
    f = OVERVIEW_FACTOR
    out = np.zeros((c, h // f, w // f), np.uint8)
    for k in range(c) if classes is None else classes:
        if block[k].any():  # cv2's INTER_AREA at an integer factor is the exact box average
            out[k] = cv2.resize(block[k], (w // f, h // f), interpolation=cv2.INTER_AREA)
    return out


_EMPTY = np.iinfo(np.uint64).max


def encode_shard(block: NDArray[np.uint8], classes: Sequence[int] | None = None) -> bytes | None:
    """Encode one full coverage shard uint8[C, SHARD_PX, SHARD_PX] as zarr v3 sharding bytes.

    Equivalent to ``array[:, rows, cols] = block`` (see the module docstring), ~5× faster. Returns None for an all-zero block.
    ``classes``: the only channels that may be non-zero (the others are skipped).
    """
    c, h, w = block.shape
    if (h, w) != (SHARD_PX, SHARD_PX):
        raise ValueError(f"a shard is {SHARD_PX}×{SHARD_PX} px, got {h}×{w}")
    n = SHARD_PX // CHUNK_PX
    index = np.full((c, n, n, 2), _EMPTY, dtype="<u8")
    parts: list[bytes] = []
    offset = 0
    zstd = _zstd()
    for k in range(c) if classes is None else classes:
        plane = block[k]
        if not plane.any():
            continue
        for i in range(n):
            for j in range(n):
                tile = plane[i * CHUNK_PX : (i + 1) * CHUNK_PX, j * CHUNK_PX : (j + 1) * CHUNK_PX]
                if not tile.any():
                    continue
                data = zstd.encode(np.ascontiguousarray(tile))
                index[k, i, j] = (offset, len(data))
                parts.append(data)
                offset += len(data)
    if not parts:
        return None
    index_bytes = index.tobytes()
    crc = np.uint32(google_crc32c.value(index_bytes)).astype("<u4").tobytes()
    return b"".join(parts) + index_bytes + crc


def _zstd() -> Any:
    from numcodecs import Zstd

    return Zstd(level=1, checksum=False)


def write_shard(store_path: str | Path, row: int, col: int, block: NDArray[np.uint8],
                classes: Sequence[int] | None = None) -> bool:
    """Write shard (row, col) of a local store's coverage array atomically; False if empty."""
    data = encode_shard(block, classes)
    if data is None:
        return False
    path = Path(store_path) / ARRAY_NAME / "c" / "0" / str(row) / str(col)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{col}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return True


def write_overview_chunk(store_path: str | Path, row: int, col: int, overview: NDArray[np.uint8]) -> None:
    """Write chunk (row, col) of a local store's overview (uint8[C, 256, 256]) atomically.

    A plain zarr v3 chunk of this array's codecs (``bytes`` + ``zstd(level=1)``).
    """
    n = SHARD_PX // OVERVIEW_FACTOR
    if overview.shape[1:] != (n, n):
        raise ValueError(f"an overview chunk is {n}×{n} px, got {overview.shape[1:]}")
    path = Path(store_path) / OVERVIEW_NAME / "c" / "0" / str(row) / str(col)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{col}.tmp")
    tmp.write_bytes(_zstd().encode(np.ascontiguousarray(overview)))
    tmp.replace(path)


def read_chunk_planes(array_dir: Path, num_classes: int, cr: int, cc: int) -> dict[int, NDArray[np.uint8]]:
    """The non-empty class planes (uint8[512, 512]) of chunk square (cr, cc) of a coverage
    array: reads the shard's index and just those inner chunks."""
    n = SHARD_PX // CHUNK_PX
    path = array_dir / "c" / "0" / str(cr // n) / str(cc // n)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        return {}
    planes = {}
    with f:
        index_nbytes = num_classes * n * n * 16
        f.seek(-(index_nbytes + 4), 2)
        index = np.frombuffer(f.read(index_nbytes), "<u8").reshape(num_classes, n, n, 2)
        zstd = _zstd()
        for k in range(num_classes):
            offset, nbytes = index[k, cr % n, cc % n]
            if offset == _EMPTY:
                continue
            f.seek(int(offset))
            data = zstd.decode(f.read(int(nbytes)))
            planes[k] = np.frombuffer(data, np.uint8).reshape(CHUNK_PX, CHUNK_PX)
    return planes
