"""The real singapore-onenorth semantic prior and the real demo ego pose pin the frame.

The prior PNG is the devkit's own 10 px/m raster of the drivable area (row = H − 10·y,
column = 10·x). Its drivable area around the real ego pose is vectorized into an
expansion file of the real schema; the store built from it must reproduce the PNG in its
own convention (rows north → south, origin of the map frame) and put the ego pose on it.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

from uvilar.maps.build import build_store
from uvilar.maps.nuscenes import NuScenesMapSource
from uvilar.maps.store import open_store

from .conftest import DEMO, MAP, PRIOR_PNG

PNG_PX_PER_M = 10
HALF_M = 60.0  # the window around the ego pose


def _polygons_of(mask: np.ndarray, col0: int, row0: int, height_px: int) -> list[Polygon]:
    """Drivable pixels of a PNG window → map-frame polygons with holes (pixel centres)."""
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)

    def to_map(c: np.ndarray) -> list[tuple[float, float]]:
        c = c.reshape(-1, 2).astype(np.float64)
        return [((col0 + u + 0.5) / PNG_PX_PER_M, (height_px - (row0 + v) - 0.5) / PNG_PX_PER_M) for u, v in c]

    out = []
    for i, c in enumerate(contours):
        if hierarchy[0][i][3] != -1 or len(c) < 3:
            continue  # holes are collected with their outer ring
        holes = [to_map(contours[j]) for j in range(len(contours)) if hierarchy[0][j][3] == i and len(contours[j]) >= 3]
        poly = Polygon(to_map(c), holes)
        out.append(poly if poly.is_valid else poly.buffer(0))
    return [p for p in out if p.area > 1.0]


@pytest.fixture(scope="module")
def prior() -> np.ndarray:
    if not PRIOR_PNG.is_file():
        pytest.skip(f"real data missing: {PRIOR_PNG}")
    png = cv2.imread(str(PRIOR_PNG), cv2.IMREAD_GRAYSCALE)
    assert png is not None
    return png


def test_store_reproduces_the_real_prior_around_the_real_ego_pose(
    prior: np.ndarray, tmp_path: Path, generator: ModuleType
) -> None:
    ego = np.array(json.loads(DEMO.read_text())["ego2global"])
    x, y = float(ego[0, 3]), float(ego[1, 3])
    h = prior.shape[0]
    # the devkit's convention: the real ego pose lies on drivable area
    assert prior[int(h - PNG_PX_PER_M * y), int(PNG_PX_PER_M * x)] == 255

    n = int(2 * HALF_M * PNG_PX_PER_M)
    # window corners on multiples of 0.5 m (5 PNG px), so that 4 store px = 10 PNG px exactly
    col0 = int(PNG_PX_PER_M * (x - HALF_M)) // 5 * 5
    row0 = h - (int(PNG_PX_PER_M * (y + HALF_M)) // 5 * 5)
    window = np.ascontiguousarray(prior[row0 : row0 + n, col0 : col0 + n])
    generator.write_expansion(tmp_path, MAP, _polygons_of((window > 127).astype(np.uint8), col0, row0, h))
    store_path = tmp_path / "prior.zarr"
    build_store(NuScenesMapSource(tmp_path, MAP), store_path, resolution_m=0.25, quiet=True)
    store = open_store(store_path)

    # the PNG window in store pixels: 10 px/m → 4 px/m by area averaging
    x0_m, y1_m = col0 / PNG_PX_PER_M, (h - row0) / PNG_PX_PER_M
    u0, v0 = store.grid.world_to_pixel(x0_m, y1_m)
    assert abs(u0 - round(float(u0))) < 1e-6 and abs(v0 - round(float(v0))) < 1e-6
    size = int(2 * HALF_M / store.resolution_m)
    ours = store.read(round(float(v0)), round(float(u0)), size, size)[store.class_index("drivable_area")]
    theirs = cv2.resize(window, (size, size), interpolation=cv2.INTER_AREA)
    inner = (slice(4, -4), slice(4, -4))  # vectorization closes shapes at the window edge
    a, b = ours[inner] >= 128, theirs[inner] >= 128
    iou = (a & b).sum() / (a | b).sum()
    # measured 0.995; any one-pixel shift of the store drops it below 0.976
    assert b.mean() > 0.1 and iou >= 0.985, f"IoU {iou:.4f} with the real prior"
    # a flipped row convention would not match
    flipped = ours[::-1][inner] >= 128
    assert (flipped & b).sum() / (flipped | b).sum() < 0.9 * iou

    # and a crop at the real ego pose sits on drivable area
    crop = store.crop(x, y, 0.0, 2.0)[store.class_index("drivable_area")]
    assert crop.mean() > 200
