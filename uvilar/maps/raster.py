"""Pure rasterization core: drawing records → per-class uint8 coverage of one block.

No I/O here. A :class:`DrawRecord` holds pixel coordinates relative to the block in the
cv2 convention (pixel centres at integers, i.e. store ``(u, v) - 0.5``), already in cv2's
fixed point (``SHIFT_BITS``: 1/16 pixel, int32; :func:`to_fixed`). Drawing is anti-aliased;
several records of one class union.

cv2's anti-aliasing widens what it draws, and we correct for it so that drawn areas match
the geometry (tests check it): an AA line covers 1.4 px at thickness 1 and
``2·ceil(t/2) + 1.4`` px at thickness ``t ≥ 2`` (measured), so a line gets the thickness
whose covered width is nearest its width (±1 px; ±0.25 m at 25 cm/px); an AA disc is
~0.5 px wider in radius; an AA fill adds a half-pixel outline, so fills are eroded by
half a pixel in :mod:`uvilar.maps.spill`.

:func:`render_block_boxes` also returns, per class, the box that holds every pixel it
drew (from each record's vertex box and its drawn width): later stages (pyramid,
encoding, statistics) touch only those boxes and never scan the block for what is empty.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import IntEnum

import cv2
import numpy as np
from numpy.typing import NDArray

SHIFT_BITS = 4
AA_LINE_EXTRA_PX = 1.4  # measured: cv2 LINE_AA of thickness t ≥ 2 covers 2·ceil(t/2) + 1.4 px
AA_DISC_EXTRA_PX = 0.5
AA_FILL_EXTRA_PX = 0.5  # the AA outline cv2 draws around a fill reaches half a pixel out
_SCALE = 1 << SHIFT_BITS
# pixels beyond a record's vertex box (and its half width) that cv2's AA may still touch
DRAW_MARGIN_PX = 2

# a class's drawn box in block pixels: rows [r0, r1), cols [c0, c1); r0 == r1 when empty
Box = tuple[int, int, int, int]


class DrawMode(IntEnum):
    FILL = 0  # rings filled together (even-odd: holes of a polygon stay empty)
    LINES = 1  # each ring is an open polyline of the given width
    DISCS = 2  # each ring is a list of disc centres of the given diameter


@dataclass(frozen=True)
class DrawRecord:
    """One class's geometry to draw in one block.

    rings: int32 [n, 2] (x=col, y=row) in 1/16 px fixed point (:func:`to_fixed`);
    box_fixed: (min_x, min_y, max_x, max_y) of all its vertices, same units.
    """

    class_index: int
    mode: DrawMode
    width_px: float
    rings: list[NDArray[np.int32]]
    box_fixed: tuple[int, int, int, int]


def to_fixed(xy: NDArray[np.float32]) -> NDArray[np.int32]:
    """Block pixel coordinates float32 [n, 2] → cv2's fixed point int32 [n, 2]."""
    result: NDArray[np.int32] = np.round(xy.astype(np.float64) * _SCALE).astype(np.int32)
    return result


def line_thickness(width_px: float) -> int:
    """The cv2 LINE_AA thickness whose drawn width is nearest ``width_px``."""
    if width_px < 2.0 + AA_LINE_EXTRA_PX:
        return 1
    return 2 * max(1, round((width_px - AA_LINE_EXTRA_PX) / 2.0))


def _disc_radius_fixed(width_px: float) -> int:
    return round(max(0.5, width_px / 2.0 - AA_DISC_EXTRA_PX) * _SCALE)


def draw(canvas: NDArray[np.uint8], record: DrawRecord) -> None:
    """Draw one record into a single-class canvas (uint8 [H, W]) in place."""
    if record.mode == DrawMode.FILL:
        pts = [r for r in record.rings if len(r) >= 3]
        if pts:
            cv2.fillPoly(canvas, pts, (255,), lineType=cv2.LINE_AA, shift=SHIFT_BITS)
    elif record.mode == DrawMode.LINES:
        pts = [r for r in record.rings if len(r) >= 2]
        if pts:
            cv2.polylines(
                canvas,
                pts,
                False,
                (255,),
                thickness=line_thickness(record.width_px),
                lineType=cv2.LINE_AA,
                shift=SHIFT_BITS,
            )
    else:
        r_fixed = _disc_radius_fixed(record.width_px)
        for ring in record.rings:
            for cx, cy in ring.tolist():
                cv2.circle(canvas, (cx, cy), r_fixed, (255,), thickness=-1, lineType=cv2.LINE_AA, shift=SHIFT_BITS)


def drawn_box(record: DrawRecord, size_px: int) -> Box:
    """Block pixels (rows [r0, r1), cols [c0, c1), clipped to the block) that hold every pixel
    :func:`draw` may change for ``record``: its vertex box widened by what cv2 draws around it."""
    if record.mode == DrawMode.LINES:
        reach = line_thickness(record.width_px) / 2.0
    elif record.mode == DrawMode.DISCS:
        reach = _disc_radius_fixed(record.width_px) / _SCALE
    else:
        reach = 0.0
    pad = math.ceil(reach) + DRAW_MARGIN_PX
    x0, y0, x1, y1 = record.box_fixed
    c0 = max(0, (x0 >> SHIFT_BITS) - pad)
    r0 = max(0, (y0 >> SHIFT_BITS) - pad)
    c1 = min(size_px, (x1 >> SHIFT_BITS) + 1 + pad + 1)
    r1 = min(size_px, (y1 >> SHIFT_BITS) + 1 + pad + 1)
    if r0 >= r1 or c0 >= c1:
        return (0, 0, 0, 0)
    return (r0, r1, c0, c1)


def union_box(a: Box, b: Box) -> Box:
    """The smallest box holding both (an empty box, r0 == r1, holds nothing)."""
    if a[0] >= a[1]:
        return b
    if b[0] >= b[1]:
        return a
    return (min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3]))


@dataclass
class Drawn:
    """What :func:`render_block_boxes` drew, per class: the box holding all of it and the cells
    (``cell_px`` squares of the block, e.g. zarr chunks) that records reached into. Every pixel
    outside a class's box and cells (and every pixel of a class not listed) is 0."""

    cell_px: int
    boxes: dict[int, Box] = field(default_factory=dict)
    cells: dict[int, NDArray[np.bool_]] = field(default_factory=dict)  # bool [n, n] per class

    def add(self, class_index: int, box: Box, cells_per_side: int) -> None:
        r0, r1, c0, c1 = box
        mask = self.cells.get(class_index)
        if mask is None:
            mask = self.cells[class_index] = np.zeros((cells_per_side, cells_per_side), np.bool_)
        n = self.cell_px
        mask[r0 // n : (r1 - 1) // n + 1, c0 // n : (c1 - 1) // n + 1] = True
        self.boxes[class_index] = union_box(self.boxes.get(class_index, (0, 0, 0, 0)), box)


def render_block_boxes(
    records: Iterable[DrawRecord], num_classes: int, size_px: int, cell_px: int | None = None
) -> tuple[NDArray[np.uint8], Drawn]:
    """Render records into a multi-hot coverage block uint8 [C, size_px, size_px], and where each
    class was drawn (:class:`Drawn`; cells of ``cell_px``, default the whole block)."""
    block = np.zeros((num_classes, size_px, size_px), dtype=np.uint8)
    drawn = Drawn(cell_px or size_px)
    per_side = -(-size_px // drawn.cell_px)
    for rec in records:
        box = drawn_box(rec, size_px)
        if box[0] >= box[1]:
            continue  # all of it in the margin around the block: draws nothing here
        draw(block[rec.class_index], rec)
        drawn.add(rec.class_index, box, per_side)
    return block, drawn


def render_plane(
    records: Iterable[DrawRecord], size_px: int, cell_px: int | None = None
) -> tuple[NDArray[np.uint8], Box, NDArray[np.bool_]]:
    """Render one class's records (in their order) into a plane uint8 [size_px, size_px]; with
    the box holding all it drew ((0, 0, 0, 0) if nothing) and the ``cell_px`` cells it reached."""
    plane = np.zeros((size_px, size_px), dtype=np.uint8)
    cell = cell_px or size_px
    per_side = -(-size_px // cell)
    cells = np.zeros((per_side, per_side), np.bool_)
    # the union of the records' drawn boxes and the cells they reach (Drawn.add, inlined: once per record)
    r0 = c0 = size_px
    r1 = c1 = 0
    for rec in records:
        b0, b1, d0, d1 = drawn_box(rec, size_px)
        if b0 < b1:
            draw(plane, rec)
            cells[b0 // cell : (b1 - 1) // cell + 1, d0 // cell : (d1 - 1) // cell + 1] = True
            r0, r1, c0, c1 = min(r0, b0), max(r1, b1), min(c0, d0), max(c1, d1)
    if r0 >= r1:
        return plane, (0, 0, 0, 0), cells
    return plane, (r0, r1, c0, c1), cells


def render_block(records: Iterable[DrawRecord], num_classes: int, size_px: int) -> NDArray[np.uint8]:
    """Render records into a multi-hot coverage block uint8 [C, size_px, size_px]."""
    return render_block_boxes(records, num_classes, size_px)[0]
