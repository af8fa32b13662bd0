"""Spilling features to per-block files on disk, so builds never hold a map in memory.

Blocks form a global grid anchored at the CRS origin: block (row, col) covers
``x ∈ [col·B, (col+1)·B)``, ``y ∈ (−(row+1)·B, −row·B]`` with ``B = block_px · resolution_m``.
Each feature is clipped (with a margin for line widths) to every block it touches and
appended to that block's file as :class:`~uvilar.maps.raster.DrawRecord` binaries.
"""

from __future__ import annotations

import struct
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry.base import BaseGeometry

from uvilar.errors import UvilarError
from uvilar.maps.features import Feature
from uvilar.maps.raster import AA_FILL_EXTRA_PX, DrawMode, DrawRecord, to_fixed

# a record: class, mode, ring count, width (px), vertex box (fixed point: x0, y0, x1, y1); then the ring
# lengths (int32) and the vertices (int32 x, y pairs in 1/16 px); SPILL_FORMAT names this layout
_HEADER = struct.Struct("<iiif4i")
SPILL_FORMAT = 2
FLUSH_BYTES = 64 * 2**20
BATCH = 4096  # features per vectorized batch
MARGIN_PX = 8
THIN_LINE_PX = 4.0  # lines thinner than this are drawn as buffered polygons


def block_name(row: int, col: int) -> str:
    return f"{row}_{col}.bin"


@dataclass(frozen=True)
class SpillSettings:
    """How a build cuts features into blocks (picklable: geometry workers get it)."""

    resolution_m: float
    block_px: int
    clip_box: tuple[float, float, float, float] | None = None
    max_blocks: int | None = None

    @property
    def block_m(self) -> float:
        return self.block_px * self.resolution_m


@dataclass
class SpilledBatch:
    """One batch of features cut into blocks: each block's record bytes, in feature order."""

    records: dict[tuple[int, int], bytes] = field(default_factory=dict)
    span: tuple[int, int, int, int] | None = None  # r0, r1, c0, c1 of the batch's features
    num_features: int = 0
    per_class: dict[int, int] = field(default_factory=dict)


def spill_batch(feats: Sequence[Feature], settings: SpillSettings) -> SpilledBatch:
    """Cut a batch of features into per-block draw records (pure; runs in any process).

    Shapely's vectorized functions do the work (buffering, bounds, ring extraction,
    coordinate transforms); only features that span several blocks are clipped one by one.
    The records of a block keep the order of the batch's features that stay in one block,
    then the pieces of those spanning several, as the build has always drawn them.
    """
    out = SpilledBatch()
    if not feats:
        return out
    res = settings.resolution_m
    geoms = np.array([f.geometry for f in feats], dtype=object)
    classes = np.array([f.class_index for f in feats], np.int32)
    width_m = np.array([f.width_m for f in feats], np.float64)
    if settings.clip_box is not None:
        geoms = shapely.clip_by_rect(geoms, *settings.clip_box)
    keep = ~shapely.is_empty(geoms)
    geoms, classes, width_m = geoms[keep], classes[keep], width_m[keep]
    if not len(geoms):
        return out
    types = shapely.get_type_id(geoms)
    polygonal = np.isin(types, (3, 6))
    mode = np.where(
        polygonal & (width_m == 0), DrawMode.FILL, np.where(np.isin(types, (0, 4)), DrawMode.DISCS, DrawMode.LINES)
    ).astype(np.int32)
    width_px = width_m / res
    thin = (mode == DrawMode.LINES) & (width_px < THIN_LINE_PX)
    if thin.any():
        # cv2's thin AA lines are too coarse (1.4 px or 3.4 px): draw thin polygons
        sub = geoms[thin]
        outline = polygonal[thin]
        sub[outline] = shapely.boundary(sub[outline])
        radius = np.maximum(0.05, width_m[thin] / 2 - AA_FILL_EXTRA_PX * res)
        geoms[thin] = shapely.buffer(sub, radius, quad_segs=2)
        mode[thin], width_px[thin] = DrawMode.FILL, 0.0
    fill = (mode == DrawMode.FILL) & ~thin
    if fill.any():
        eroded = shapely.buffer(geoms[fill], -AA_FILL_EXTRA_PX * res, join_style="mitre")
        sub = geoms[fill]
        ok = ~shapely.is_empty(eroded)
        sub[ok] = eroded[ok]
        geoms[fill] = sub
    b = settings.block_m
    pad = (width_px / 2.0 + MARGIN_PX) * res
    bounds = shapely.bounds(geoms)
    c0 = np.floor((bounds[:, 0] - pad) / b).astype(np.int64)
    c1 = np.floor((bounds[:, 2] + pad) / b).astype(np.int64)
    r0 = np.floor(-(bounds[:, 3] + pad) / b).astype(np.int64)
    r1 = np.floor(-(bounds[:, 1] - pad) / b).astype(np.int64)
    out.span = (int(r0.min()), int(r1.max()), int(c0.min()), int(c1.max()))
    check_span(out.span, settings)
    single = (r0 == r1) & (c0 == c1)
    pieces = list(geoms[single])
    meta = [
        (int(r), int(c), int(k), int(m), float(w))
        for r, c, k, m, w in zip(r0[single], c0[single], classes[single], mode[single], width_px[single], strict=True)
    ]
    for i in np.flatnonzero(~single):
        info = (int(classes[i]), int(mode[i]), float(width_px[i]))
        for row, col, part in _split_blocks(geoms[i], int(r0[i]), int(r1[i]), int(c0[i]), int(c1[i]), float(pad[i]), b):
            pieces.append(part)
            meta.append((row, col, *info))
    out.records = _encode_pieces(np.array(pieces, dtype=object), meta, settings)
    out.num_features = len(geoms)
    out.per_class = {int(k): int(n) for k, n in zip(*np.unique(classes, return_counts=True), strict=True)}
    return out


def _split_blocks(
    geom: BaseGeometry, r0: int, r1: int, c0: int, c1: int, pad: float, b: float
) -> Iterator[tuple[int, int, BaseGeometry]]:
    """Clip a geometry to every block of rows r0..r1 × cols c0..c1 (each padded; blocks of
    ``b`` metres).

    Halves the range recursively, so a forest polygon spanning a thousand blocks is
    clipped O(log) times per vertex instead of once per block.
    """
    part = shapely.clip_by_rect(geom, c0 * b - pad, -(r1 + 1) * b - pad, (c1 + 1) * b + pad, -r0 * b + pad)
    if shapely.is_empty(part):
        return
    if r0 == r1 and c0 == c1:
        yield r0, c0, part
    elif r1 - r0 >= c1 - c0:
        mid = (r0 + r1) // 2
        yield from _split_blocks(part, r0, mid, c0, c1, pad, b)
        yield from _split_blocks(part, mid + 1, r1, c0, c1, pad, b)
    else:
        mid = (c0 + c1) // 2
        yield from _split_blocks(part, r0, r1, c0, mid, pad, b)
        yield from _split_blocks(part, r0, r1, mid + 1, c1, pad, b)


def _encode_pieces(
    pieces: NDArray[np.object_], meta: list[tuple[int, int, int, int, float]], settings: SpillSettings
) -> dict[tuple[int, int], bytes]:
    """Each piece (clipped to its block) as a draw record: header, ring lengths, fixed-point
    block pixel coordinates; joined per block in order."""
    if not len(pieces):
        return {}
    parts, owner = shapely.get_parts(pieces, return_index=True)
    while True:  # collections from clipping may nest multi-geometries
        multi = shapely.get_type_id(parts) >= 4
        if not multi.any():
            break
        sub, sub_owner = shapely.get_parts(parts[multi], return_index=True)
        parts = np.concatenate([parts[~multi], sub])
        owner = np.concatenate([owner[~multi], owner[multi][sub_owner]])
    is_poly = shapely.get_type_id(parts) == 3
    rings, ring_part = shapely.get_rings(parts[is_poly], return_index=True)
    linear = np.concatenate([rings, parts[~is_poly]])
    linear_owner = np.concatenate([owner[is_poly][ring_part], owner[~is_poly]])
    coords, coord_ring = shapely.get_coordinates(linear, return_index=True)
    ring_len = np.bincount(coord_ring, minlength=len(linear))
    # order rings by piece, then gather their coordinates contiguously
    order = np.argsort(linear_owner, kind="stable")
    lens = ring_len[order]
    starts = (np.cumsum(ring_len) - ring_len)[order]
    gather = np.arange(int(lens.sum())) + np.repeat(starts - (np.cumsum(lens) - lens), lens)
    coords = coords[gather]
    ring_owner = linear_owner[order]
    rings_per_piece = np.bincount(ring_owner, minlength=len(pieces))
    coords_per_piece = np.bincount(ring_owner, weights=lens, minlength=len(pieces)).astype(np.int64)
    b, res = settings.block_m, settings.resolution_m
    rows = np.array([m[0] for m in meta], np.float64)
    cols = np.array([m[1] for m in meta], np.float64)
    coord_owner = np.repeat(np.arange(len(pieces)), coords_per_piece)
    # world → block-relative cv2 pixel coordinates (pixel centres at integers), fixed point
    px = np.empty(coords.shape, "<f4")
    px[:, 0] = (coords[:, 0] - cols[coord_owner] * b) / res - 0.5
    px[:, 1] = (-rows[coord_owner] * b - coords[:, 1]) / res - 0.5
    fixed = to_fixed(px).astype("<i4")
    lens32 = lens.astype("<i4")
    ring_at = np.concatenate([[0], np.cumsum(rings_per_piece)])
    coord_at = np.concatenate([[0], np.cumsum(coords_per_piece)])
    # each piece's vertex box, for the drawn-box bookkeeping (raster.drawn_box)
    has = coords_per_piece > 0
    lo = np.zeros((len(pieces), 2), np.int64)
    hi = np.zeros((len(pieces), 2), np.int64)
    if has.any():
        at = coord_at[:-1][has]
        lo[has] = np.minimum.reduceat(fixed, at, axis=0)
        hi[has] = np.maximum.reduceat(fixed, at, axis=0)
    chunks: dict[tuple[int, int], list[bytes]] = defaultdict(list)
    for p, (row, col, cls, mode, width) in enumerate(meta):
        n_rings = int(rings_per_piece[p])
        if n_rings == 0:
            continue
        head = _HEADER.pack(cls, mode, n_rings, width, int(lo[p, 0]), int(lo[p, 1]), int(hi[p, 0]), int(hi[p, 1]))
        chunks[(row, col)].append(
            head + lens32[ring_at[p] : ring_at[p + 1]].tobytes() + fixed[coord_at[p] : coord_at[p + 1]].tobytes()
        )
    return {key: b"".join(v) for key, v in chunks.items()}


def check_span(span: tuple[int, int, int, int], settings: SpillSettings) -> None:
    """Refuse features that would make the grid (rows r0..r1 × cols c0..c1 of blocks) more than
    ``max_blocks`` blocks (before any is clipped or written)."""
    r0, r1, c0, c1 = span
    blocks = (r1 - r0 + 1) * (c1 - c0 + 1)
    if settings.max_blocks is not None and blocks > settings.max_blocks:
        px = blocks * settings.block_px**2
        raise UvilarError(
            f"the map's features span {c1 - c0 + 1} × {r1 - r0 + 1} blocks ({px / 1e9:.3g} gigapixels) at "
            f"{settings.resolution_m:g} m/px, more than --max-pixels {settings.max_blocks * settings.block_px**2:,}; "
            "choose a coarser --resolution or a smaller --bbox, or raise --max-pixels"
        )


class Spiller:
    """Collects features in batches of ``BATCH``, cuts them per block (:func:`spill_batch`,
    here or in a worker process: :meth:`add_spilled`) and appends them to
    ``spill_dir/ROW_COL.bin``. ``clip_box`` (CRS metres) limits the whole map.
    """

    def __init__(
        self,
        spill_dir: Path,
        resolution_m: float,
        block_px: int,
        clip_box: tuple[float, float, float, float] | None = None,
        *,
        max_blocks: int | None = None,
        max_bytes: int | None = None,
    ) -> None:
        self.dir = spill_dir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.settings = SpillSettings(resolution_m, block_px, clip_box, max_blocks)
        self.resolution_m = resolution_m
        self.block_px = block_px
        self._pending: list[Feature] = []
        self._buffers: dict[tuple[int, int], list[bytes]] = defaultdict(list)
        self._buffered = 0
        self.blocks: set[tuple[int, int]] = set()
        self.num_features = 0
        self.per_class: dict[int, int] = defaultdict(int)
        # bounds: the grid the blocks span (rows × cols) and the bytes written to disk
        self.max_bytes = max_bytes
        self.bytes_written = 0
        self._span: tuple[int, int, int, int] | None = None  # r0, r1, c0, c1 of all features

    def add(self, feature: Feature) -> None:
        self._pending.append(feature)
        if len(self._pending) >= BATCH:
            self._process()

    def _process(self) -> None:
        feats, self._pending = self._pending, []
        if feats:
            self.add_spilled(spill_batch(feats, self.settings))

    def add_spilled(self, batch: SpilledBatch) -> None:
        """Append one cut batch (:func:`spill_batch`) to the blocks' buffers, in call order."""
        if batch.span is None:
            return
        span = batch.span
        if self._span is not None:
            span = (
                min(span[0], self._span[0]),
                max(span[1], self._span[1]),
                min(span[2], self._span[2]),
                max(span[3], self._span[3]),
            )
        check_span(span, self.settings)
        self._span = span
        for key, data in batch.records.items():
            self._buffers[key].append(data)
            self._buffered += len(data)
            self.blocks.add(key)
        self.num_features += batch.num_features
        for k, n in batch.per_class.items():
            self.per_class[k] += n
        if self._buffered > FLUSH_BYTES:
            self._flush_buffers()

    def _flush_buffers(self) -> None:
        size = sum(len(c) for chunks in self._buffers.values() for c in chunks)
        if self.max_bytes is not None and self.bytes_written + size > self.max_bytes:
            raise UvilarError(
                f"the features spilled to {self.dir} would pass {self.max_bytes / 2**30:.3g} GiB, what the free "
                "disk space there allows a build; free some space, put --out on a larger disk, or build a smaller "
                "--bbox or a coarser --resolution"
            )
        for (row, col), chunks in self._buffers.items():
            with open(self.dir / block_name(row, col), "ab") as f:
                f.write(b"".join(chunks))
        self.bytes_written += size
        self._buffers.clear()
        self._buffered = 0

    def flush(self) -> None:
        """Process pending features and append all buffered records to their block files."""
        self._process()
        self._flush_buffers()


def read_block(path: Path) -> Iterator[DrawRecord]:
    """Parse a block's spill file back into draw records."""
    data = path.read_bytes()
    pos, end, head = 0, len(data), _HEADER.size
    unpack = _HEADER.unpack_from
    while pos < end:
        cls, mode, n, width, x0, y0, x1, y1 = unpack(data, pos)
        pos += head
        lengths = np.frombuffer(data, "<i4", count=n, offset=pos)
        pos += 4 * n
        if n == 1:
            total = int(lengths[0])
            xy = np.frombuffer(data, "<i4", count=2 * total, offset=pos).reshape(total, 2)
            rings = [xy]
        else:
            ends = np.cumsum(lengths).tolist()
            total = ends[-1]
            xy = np.frombuffer(data, "<i4", count=2 * total, offset=pos).reshape(total, 2)
            rings = [xy[a:e] for a, e in zip([0, *ends[:-1]], ends, strict=True)]
        pos += 8 * total
        yield DrawRecord(cls, DrawMode(mode), width, rings, (x0, y0, x1, y1))
