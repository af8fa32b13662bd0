"""Pyramid levels of the tile store and area-correct crops at coarser resolutions."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from uvilar.errors import UvilarError
from uvilar.maps.grid import Grid
from uvilar.maps.info import format_info, store_info
from uvilar.maps.preview import read_downsampled, render_png
from uvilar.maps.store import StoreMetadata, TileStore, open_store, write_store
from uvilar.maps.taxonomy import ClassInfo

from .conftest import as_version_1

SIZE_M = 64.0


def _poses(store: TileStore, n: int = 16) -> list[tuple[float, float, float]]:
    """Random rotated poses well inside the map (seeded)."""
    rng = np.random.default_rng(1)
    x0, y0, x1, y1 = store.grid.bounds_m
    m = SIZE_M
    return [(rng.uniform(x0 + m, x1 - m), rng.uniform(y0 + m, y1 - m), rng.uniform(-np.pi, np.pi)) for _ in range(n)]


def _relative_differences(store: TileStore, resolution_m: float, **crop_kwargs: object) -> dict[str, float]:
    """Per class: mean |crop − reference| / mean(reference), the reference being the crop at
    the store's resolution box-averaged to ``resolution_m`` (the area average of the raster)."""
    f = round(resolution_m / store.resolution_m)
    diff = np.zeros(store.num_classes)
    mass = np.zeros(store.num_classes)
    for x, y, yaw in _poses(store):
        fine = store.crop(x, y, yaw, SIZE_M, channels_last=True).astype(np.float32)
        n = fine.shape[0] // f
        ref = cv2.resize(fine, (n, n), interpolation=cv2.INTER_AREA).reshape(n, n, -1)
        crop = store.crop(x, y, yaw, SIZE_M, resolution_m=resolution_m, channels_last=True, **crop_kwargs).astype(
            np.float32
        )  # type: ignore[arg-type]
        diff += np.abs(crop - ref).reshape(-1, store.num_classes).mean(axis=0)
        mass += ref.reshape(-1, store.num_classes).mean(axis=0)
    return {name: float(diff[k] / mass[k]) for k, name in enumerate(store.class_names) if mass[k] > 0.01}


def test_build_writes_levels_and_info_lists_them(berlin_store: TileStore) -> None:
    assert berlin_store.metadata.format_version == 2
    assert berlin_store.level_factors == (1, 2, 4, 8)
    info = store_info(berlin_store)
    assert [(lv["factor"], lv["resolution_m"], lv["size_px"]) for lv in info["levels"]] == [
        (1, 0.25, [4096, 4096]),
        (2, 0.5, [2048, 2048]),
        (4, 1.0, [1024, 1024]),
        (8, 2.0, [512, 512]),
    ]
    text = format_info(info)
    assert "0.5 m/px (2×, coverage_2x, fast reader)" in text and "1 m/px (4×, coverage_4x" in text
    # every level is the area average of full resolution (here: one 512 m block, 4 ways)
    full = berlin_store.read(1024, 1024, 2048, 2048).astype(np.float64)
    for f in (2, 4, 8):
        level = berlin_store.read(1024 // f, 1024 // f, 2048 // f, 2048 // f, factor=f).astype(np.float64)
        expected = full.reshape(13, 2048 // f, f, 2048 // f, f).mean(axis=(2, 4))
        assert np.abs(level - expected).max() <= 1.5, f  # uint8 rounding, ½ per 2× step


@pytest.mark.parametrize("resolution_m", [0.5, 1.0])
def test_coarse_crops_are_area_averages_for_every_class(
    berlin_store: TileStore, resolution_m: float, tmp_path: Path
) -> None:
    exact = _relative_differences(berlin_store, resolution_m)
    assert len(exact) >= 9  # roads, lines, buildings, points … are all in this map
    assert max(exact.values()) < 0.02, exact
    # before: bilinear point samples of the 0.25 m raster at the crop's pitch (format 1's
    # only way; ``sampling="level"`` on a store without levels still does it)
    v1 = open_store(as_version_1(berlin_store.path, tmp_path / "v1.zarr"))
    before = _relative_differences(v1, resolution_m, sampling="level")
    thin = ("road_centreline", "building_outline", "barrier")
    assert min(before[k] for k in thin) > (0.08 if resolution_m == 0.5 else 0.2), before
    assert all(exact[k] < before[k] / 5 for k in thin)


def test_faster_samplings(berlin_store: TileStore) -> None:
    assert berlin_store.sampling(1.0) == (1, 4, False)  # exact: 4 × 4 samples of full resolution
    assert berlin_store.sampling(1.0, "box") == (1, 4, True)  # a 4 × 4 box filter, one sample
    assert berlin_store.sampling(1.0, "level") == (4, 1, False)  # one sample of the 1 m level
    assert berlin_store.sampling(0.6, "level") == (2, 1, False)  # the coarsest level not coarser
    assert berlin_store.sampling(0.1) == (1, 1, False)  # finer than the store: bilinear
    # box: the unrotated footprint, a few % off on thin classes; level: blurrier still
    box = _relative_differences(berlin_store, 1.0, sampling="box")
    level = _relative_differences(berlin_store, 1.0, sampling="level")
    assert max(box.values()) < 0.05 and box["road"] < 0.01
    assert max(level.values()) < 0.6 and all(box[k] < level[k] for k in box)
    # north-up on pixel corners, the box is the rotated footprint: box equals exact
    x, y = berlin_store.grid.pixel_to_world(2000, 2000)
    exact = berlin_store.crop(float(x), float(y), np.pi / 2, 80.0, resolution_m=1.0).astype(int)
    boxed = berlin_store.crop(float(x), float(y), np.pi / 2, 80.0, resolution_m=1.0, sampling="box").astype(int)
    assert exact.sum() > 0 and np.abs(exact - boxed).max() <= 1
    x, y, yaw = _poses(berlin_store)[0]
    for sampling in ("exact", "box", "level"):  # all are area averages: the mass is kept
        crop = berlin_store.crop(x, y, yaw, SIZE_M, resolution_m=1.0, sampling=sampling).astype(float)
        ref = berlin_store.crop(x, y, yaw, SIZE_M, resolution_m=0.25).astype(float)
        assert crop.sum() * 16 == pytest.approx(ref.sum(), rel=0.01)
    with pytest.raises(UvilarError, match=r"sampling 'fast' is not one of \['exact', 'box', 'level'\]"):
        berlin_store.crop(x, y, yaw, SIZE_M, resolution_m=1.0, sampling="fast")


def test_coarse_crops_are_zero_outside_the_map(tmp_path: Path) -> None:
    # a map fully covered by one class, 100 m square: inside 255, outside 0, at every level
    g = Grid(0.0, 100.0, 0.25, 400, 400)
    meta = StoreMetadata("EPSG:32632", g, (ClassInfo("a", "area"),), {}, "t", "", {})
    store = write_store(tmp_path / "full.zarr", np.full((1, 400, 400), 255, np.uint8), meta)
    valid = store.crop_valid(0.0, 0.0, 0.3, 60.0, resolution_m=1.0)
    assert 0.2 < valid.mean() < 0.3
    inside = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    outside = ~cv2.dilate(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    for sampling in ("exact", "box", "level"):
        crop = store.crop(0.0, 0.0, 0.3, 60.0, resolution_m=1.0, sampling=sampling)[0]
        assert (crop[inside] == 255).all() and not crop[outside].any(), sampling


def test_version_1_stores_open_and_crop_as_before(berlin_store: TileStore, tmp_path: Path) -> None:
    v1 = open_store(as_version_1(berlin_store.path, tmp_path / "v1.zarr"))
    assert v1.metadata.format_version == 1 and v1.level_factors == (1, 8)
    assert "2 m/px (8×, overview" in format_info(store_info(v1))
    for x, y, yaw in _poses(berlin_store, 3):
        for res in (0.25, 1.0):
            np.testing.assert_array_equal(
                v1.crop(x, y, yaw, 50.0, resolution_m=res), berlin_store.crop(x, y, yaw, 50.0, resolution_m=res)
            )


def test_render_reads_the_coarse_levels(berlin_store: TileStore, tmp_path: Path) -> None:
    import shutil

    coverage, m_per_px = read_downsampled(berlin_store, None, 512)
    assert m_per_px == 2.0 and coverage.shape == (512, 512, 13)
    expected = berlin_store.read_window(0, 0, 4096, 4096).reshape(512, 8, 512, 8, 13).mean(axis=(1, 3))
    assert np.abs(coverage - expected).mean() < 0.2
    # without its full-resolution shards, the store still renders the same pictures at 1 m and 2 m
    bare = tmp_path / "bare.zarr"
    shutil.copytree(berlin_store.path, bare)
    shutil.rmtree(bare / "coverage" / "c")
    bare_store = open_store(bare)
    for max_px in (512, 1024):
        np.testing.assert_array_equal(
            read_downsampled(bare_store, None, max_px)[0], read_downsampled(berlin_store, None, max_px)[0]
        )
    out = render_png(bare_store, tmp_path / "map.png", max_px=1024, legend=False)
    assert cv2.imread(str(out)).shape == (1024, 1024, 3)


def test_crops_along_a_drive_equal_crops_from_a_fresh_store(berlin_store: TileStore) -> None:
    # crops reuse the windows and tiles of the crops before them; the result must not depend on it
    drive = open_store(berlin_store.path)
    cx, cy = 20.0, -30.0
    for step in range(0, 120, 7):
        x, y, yaw = cx + 0.8 * step, cy + 0.6 * step, 0.6 + 0.01 * step
        for res, how in ((0.25, "exact"), (1.0, "exact"), (0.5, "level"), (1.0, "box"), (0.5, "box"), (2.0, "level")):
            fresh = open_store(berlin_store.path, cache_mb=16)
            np.testing.assert_array_equal(
                drive.crop(x, y, yaw, 90.0, resolution_m=res, sampling=how),
                fresh.crop(x, y, yaw, 90.0, resolution_m=res, sampling=how),
            )
            np.testing.assert_array_equal(
                drive.crop(x, y, yaw, 90.0, resolution_m=res, sampling=how, channels_last=True),
                fresh.crop(x, y, yaw, 90.0, resolution_m=res, sampling=how).transpose(1, 2, 0),
            )
