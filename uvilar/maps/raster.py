"""Pure rasterization core: drawing records → per-class uint8 coverage of one block.

No I/O here. A :class:`DrawRecord` holds pixel coordinates relative to the block in the
cv2 convention (pixel centres at integers, i.e. store ``(u, v) - 0.5``). Drawing is
anti-aliased with 1/16-pixel vertex precision; several records of one class union.

cv2's anti-aliasing widens what it draws, and we correct for it so that drawn areas match
the geometry (tests check it): an AA line covers 1.4 px at thickness 1 and
``2·ceil(t/2) + 1.4`` px at thickness ``t ≥ 2`` (measured), so a line gets the thickness
whose covered width is nearest its width (±1 px; ±0.25 m at 25 cm/px); an AA disc is
~0.5 px wider in radius; an AA fill adds a half-pixel outline, so fills are eroded by
half a pixel in :mod:`uvilar.maps.spill`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum

import cv2
import numpy as np
from numpy.typing import NDArray

SHIFT_BITS = 4
AA_LINE_EXTRA_PX = 1.4  # measured: cv2 LINE_AA of thickness t ≥ 2 covers 2·ceil(t/2) + 1.4 px
AA_DISC_EXTRA_PX = 0.5
AA_FILL_EXTRA_PX = 0.5  # the AA outline cv2 draws around a fill reaches half a pixel out
_SCALE = 1 << SHIFT_BITS


class DrawMode(IntEnum):
    FILL = 0  # rings filled together (even-odd: holes of a polygon stay empty)
    LINES = 1  # each ring is an open polyline of the given width
    DISCS = 2  # each ring is a list of disc centres of the given diameter


@dataclass(frozen=True)
class DrawRecord:
    """One class's geometry to draw in one block. rings: list of float32 [n, 2] (x=col, y=row)."""

    class_index: int
    mode: DrawMode
    width_px: float
    rings: list[NDArray[np.float32]]


def _fixed(ring: NDArray[np.float32]) -> NDArray[np.int32]:
    result: NDArray[np.int32] = np.round(ring.astype(np.float64) * _SCALE).astype(np.int32).reshape(-1, 1, 2)
    return result


def line_thickness(width_px: float) -> int:
    """The cv2 LINE_AA thickness whose drawn width is nearest ``width_px``."""
    if width_px < 2.0 + AA_LINE_EXTRA_PX:
        return 1
    return 2 * max(1, round((width_px - AA_LINE_EXTRA_PX) / 2.0))


def draw(canvas: NDArray[np.uint8], record: DrawRecord) -> None:
    """Draw one record into a single-class canvas (uint8 [H, W]) in place."""
    if record.mode == DrawMode.FILL:
        pts = [_fixed(r) for r in record.rings if len(r) >= 3]
        if pts:
            cv2.fillPoly(canvas, pts, (255,), lineType=cv2.LINE_AA, shift=SHIFT_BITS)
    elif record.mode == DrawMode.LINES:
        thickness = line_thickness(record.width_px)
        pts = [_fixed(r) for r in record.rings if len(r) >= 2]
        if pts:
            cv2.polylines(canvas, pts, False, (255,), thickness=thickness, lineType=cv2.LINE_AA,
                          shift=SHIFT_BITS)
    else:
        radius = max(0.5, record.width_px / 2.0 - AA_DISC_EXTRA_PX)
        r_fixed = round(radius * _SCALE)
        for ring in record.rings:
            for cx, cy in _fixed(ring).reshape(-1, 2):
                cv2.circle(canvas, (int(cx), int(cy)), r_fixed, (255,), thickness=-1,
                           lineType=cv2.LINE_AA, shift=SHIFT_BITS)


def render_block(records: Iterable[DrawRecord], num_classes: int, size_px: int) -> NDArray[np.uint8]:
    """Render records into a multi-hot coverage block uint8 [C, size_px, size_px]."""
    block = np.zeros((num_classes, size_px, size_px), dtype=np.uint8)
    for rec in records:
        draw(block[rec.class_index], rec)
    return block
