"""The rasterizer knows where it drew: every drawn pixel lies in the box and cells it reports."""

from __future__ import annotations

import numpy as np
import pytest

from uvilar.maps.raster import (
    DrawMode,
    DrawRecord,
    draw,
    render_block_boxes,
    render_plane,
    to_fixed,
)

SIZE = 256


def _record(mode: DrawMode, width_px: float, rings: list[np.ndarray]) -> DrawRecord:
    fixed = [to_fixed(r.astype(np.float32)) for r in rings]
    allv = np.concatenate(fixed)
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    return DrawRecord(0, mode, width_px, fixed, (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])))


@pytest.mark.parametrize("mode", list(DrawMode))
def test_every_drawn_pixel_lies_in_the_reported_box_and_cells(mode: DrawMode) -> None:
    rng = np.random.default_rng(int(mode))
    for _ in range(40):
        n = int(rng.integers(3, 8))
        centre = rng.uniform(-20, SIZE + 20, 2)
        ring = centre + rng.uniform(-30, 30, (n, 2))
        width = float(rng.uniform(1, 30)) if mode != DrawMode.FILL else 0.0
        rec = _record(mode, width, [ring])
        plane, box, cells = render_plane([rec], SIZE, 64)
        alone = np.zeros((SIZE, SIZE), np.uint8)
        draw(alone, rec)
        np.testing.assert_array_equal(plane, alone)  # skipping records off the block changes nothing
        r0, r1, c0, c1 = box
        outside = plane.copy()
        outside[r0:r1, c0:c1] = 0
        assert not outside.any(), "a pixel was drawn outside the reported box"
        rows, cols = np.nonzero(plane)
        assert cells[rows // 64, cols // 64].all(), "a pixel was drawn in a cell not reported"


def test_block_boxes_are_per_class_and_classes_without_records_are_absent() -> None:
    a = _record(DrawMode.FILL, 0.0, [np.array([[10, 10], [40, 10], [40, 30], [10, 30]])])
    b = DrawRecord(2, DrawMode.LINES, 6.0, *_line_parts(np.array([[100, 200], [220, 210]])))
    block, drawn = render_block_boxes([a, b], 3, SIZE, 64)
    assert set(drawn.boxes) == {0, 2} and not block[1].any()
    assert drawn.cells[0].sum() == 1 and drawn.cells[2][3].any()


def _line_parts(xy: np.ndarray) -> tuple[list[np.ndarray], tuple[int, int, int, int]]:
    fixed = to_fixed(xy.astype(np.float32))
    lo, hi = fixed.min(axis=0), fixed.max(axis=0)
    return [fixed], (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
