"""Spilling features to per-block files on disk, so builds never hold a map in memory.

Blocks form a global grid anchored at the CRS origin: block (row, col) covers
``x ∈ [col·B, (col+1)·B)``, ``y ∈ (−(row+1)·B, −row·B]`` with ``B = block_px · resolution_m``.
Each feature is clipped (with a margin for line widths) to every block it touches and
appended to that block's file as :class:`~uvilar.maps.raster.DrawRecord` binaries.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry.base import BaseGeometry

from uvilar.maps.features import Feature
from uvilar.maps.raster import AA_FILL_EXTRA_PX, DrawMode, DrawRecord

_HEADER = np.dtype([("class_index", "<i4"), ("mode", "<i4"), ("n_rings", "<i4"), ("width_px", "<f4")])
FLUSH_BYTES = 64 * 2**20
MARGIN_PX = 8
THIN_LINE_PX = 4.0  # lines thinner than this are drawn as buffered polygons


def block_name(row: int, col: int) -> str:
    return f"{row}_{col}.bin"


def _split(linear: Any) -> list[NDArray[np.float64]]:
    coords, index = shapely.get_coordinates(linear, return_index=True)
    if len(coords) == 0:
        return []
    return np.split(coords, np.flatnonzero(np.diff(index)) + 1)


def _rings_of(geom: BaseGeometry) -> list[NDArray[np.float64]]:
    """Coordinate arrays of a geometry: every ring of every polygon, every line, every point.

    Fills draw all rings of a polygon together (holes stay empty); outlines draw each ring.
    This runs once per feature and block, so the common types take one shapely call.
    """
    type_id = shapely.get_type_id(geom)
    if type_id in (1, 2):  # LineString, LinearRing
        return [shapely.get_coordinates(geom)]
    if type_id in (0, 4):  # Point, MultiPoint: one array of disc centres
        return [shapely.get_coordinates(geom)]
    if type_id == 3 and shapely.get_num_interior_rings(geom) == 0:  # the common building
        return [shapely.get_coordinates(geom)]
    if type_id in (3, 6):  # Polygon, MultiPolygon
        return _split(shapely.get_rings(shapely.get_parts(geom)))
    if type_id == 5:  # MultiLineString
        return _split(shapely.get_parts(geom))
    out: list[NDArray[np.float64]] = []
    for part in shapely.get_parts(geom):  # GeometryCollection (e.g. from clipping)
        out.extend(_rings_of(part))
    return out


def draw_mode(feature: Feature) -> DrawMode:
    gt = feature.geometry.geom_type
    if gt in ("Polygon", "MultiPolygon"):
        return DrawMode.LINES if feature.width_m > 0 else DrawMode.FILL
    if gt in ("Point", "MultiPoint"):
        return DrawMode.DISCS
    return DrawMode.LINES


class Spiller:
    """Accumulates clipped features per block and appends them to ``spill_dir/ROW_COL.bin``."""

    def __init__(self, spill_dir: Path, resolution_m: float, block_px: int) -> None:
        self.dir = spill_dir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.resolution_m = resolution_m
        self.block_px = block_px
        self.block_m = block_px * resolution_m
        self._buffers: dict[tuple[int, int], list[bytes]] = defaultdict(list)
        self._buffered = 0
        self.blocks: set[tuple[int, int]] = set()
        self.num_features = 0
        self.per_class: dict[int, int] = defaultdict(int)
        self.bounds = [math.inf, math.inf, -math.inf, -math.inf]

    def add(self, feature: Feature, clip_box: tuple[float, float, float, float] | None = None) -> None:
        geom = feature.geometry
        if clip_box is not None:
            geom = shapely.clip_by_rect(geom, *clip_box)
        if shapely.is_empty(geom):
            return
        mode = draw_mode(feature)
        width_px = feature.width_m / self.resolution_m
        if mode == DrawMode.LINES and width_px < THIN_LINE_PX:
            # cv2's thin AA lines are too coarse (1.4 px or 3.4 px): draw a thin polygon
            if shapely.get_type_id(geom) in (3, 6):
                geom = shapely.boundary(geom)
            radius_m = max(0.05, feature.width_m / 2 - AA_FILL_EXTRA_PX * self.resolution_m)
            geom = shapely.buffer(geom, radius_m, quad_segs=2)
            mode, width_px = DrawMode.FILL, 0.0
        elif mode == DrawMode.FILL:
            eroded = shapely.buffer(geom, -AA_FILL_EXTRA_PX * self.resolution_m, join_style="mitre")
            if not shapely.is_empty(eroded):
                geom = eroded
        pad_m = (width_px / 2.0 + MARGIN_PX) * self.resolution_m
        minx, miny, maxx, maxy = shapely.bounds(geom).tolist()
        b = self.block_m
        c0, c1 = math.floor((minx - pad_m) / b), math.floor((maxx + pad_m) / b)
        r0, r1 = math.floor(-(maxy + pad_m) / b), math.floor(-(miny - pad_m) / b)
        single = r0 == r1 and c0 == c1
        for row in range(r0, r1 + 1):
            for col in range(c0, c1 + 1):
                x0, y1 = col * b, -row * b
                part = geom if single else shapely.clip_by_rect(
                    geom, x0 - pad_m, y1 - b - pad_m, x0 + b + pad_m, y1 + pad_m)
                if not single and shapely.is_empty(part):
                    continue
                rings = _rings_of(part)
                if not rings:
                    continue
                self._append((row, col), feature.class_index, mode, width_px, rings, x0, y1)
        self.num_features += 1
        self.per_class[feature.class_index] += 1
        self.bounds = [min(self.bounds[0], minx), min(self.bounds[1], miny),
                       max(self.bounds[2], maxx), max(self.bounds[3], maxy)]
        if self._buffered > FLUSH_BYTES:
            self.flush()

    def _append(self, key: tuple[int, int], class_index: int, mode: DrawMode, width_px: float,
                rings: list[NDArray[np.float64]], x0: float, y1: float) -> None:
        header = np.zeros(1, _HEADER)
        header[0] = (class_index, int(mode), len(rings), width_px)
        lengths = np.array([len(r) for r in rings], dtype="<i4")
        xy = np.concatenate([r[:, :2] for r in rings], axis=0)
        # world → block-relative cv2 pixel coordinates (pixel centres at integers)
        px = np.empty_like(xy, dtype="<f4")
        px[:, 0] = (xy[:, 0] - x0) / self.resolution_m - 0.5
        px[:, 1] = (y1 - xy[:, 1]) / self.resolution_m - 0.5
        chunk = header.tobytes() + lengths.tobytes() + px.tobytes()
        self._buffers[key].append(chunk)
        self._buffered += len(chunk)
        self.blocks.add(key)

    def flush(self) -> None:
        for (row, col), chunks in self._buffers.items():
            with open(self.dir / block_name(row, col), "ab") as f:
                f.write(b"".join(chunks))
        self._buffers.clear()
        self._buffered = 0


def read_block(path: Path) -> Iterator[DrawRecord]:
    """Parse a block's spill file back into draw records."""
    data = path.read_bytes()
    pos = 0
    while pos < len(data):
        header = np.frombuffer(data, _HEADER, count=1, offset=pos)[0]
        pos += _HEADER.itemsize
        n = int(header["n_rings"])
        lengths = np.frombuffer(data, "<i4", count=n, offset=pos)
        pos += 4 * n
        total = int(lengths.sum())
        xy = np.frombuffer(data, "<f4", count=2 * total, offset=pos).reshape(total, 2)
        pos += 8 * total
        splits = np.cumsum(lengths)[:-1]
        yield DrawRecord(int(header["class_index"]), DrawMode(int(header["mode"])),
                         float(header["width_px"]), list(np.split(xy, splits)))
