"""Fixtures: generated nuScenes / KITTI datasets (real calibration, real images where they
exist) and small tile stores written with the real store writer."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import pytest

from uvilar.maps.grid import Grid
from uvilar.maps.store import StoreMetadata, TileStore, write_store
from uvilar.maps.taxonomy import ClassInfo

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO / ".." / "shared" / "data"
PRIOR_PNG = SHARED / "nuscenes" / "maps" / "53992ee3023e5494b90c316c183be829.png"
DEMO = SHARED / "nuscenes" / "demo_sample.json"
UTM32 = "EPSG:32632"
# the onenorth map frame as a PROJ CRS (spherical azimuthal equidistant at the devkit's origin)
ONENORTH_CRS = "+proj=aeqd +lat_0=1.2882100868743724 +lon_0=103.78475189208984 +R=6378137 +units=m +no_defs"


def make_store(
    path: Path,
    crs: str,
    bounds_m: tuple[float, float, float, float],
    resolution_m: float,
    num_classes: int = 3,
    source: dict | None = None,
    seed: int = 0,
) -> TileStore:
    """A store with a seeded blocky pattern (so crops are informative) covering bounds_m."""
    grid = Grid.covering(*bounds_m, resolution_m)
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(num_classes, grid.height_px // 8 + 1, grid.width_px // 8 + 1), dtype=np.uint8)
    cov = np.ascontiguousarray(
        np.stack([cv2.resize(c, (grid.width_px, grid.height_px), interpolation=cv2.INTER_NEAREST) for c in small])
    )
    meta = StoreMetadata(
        crs=crs,
        grid=grid,
        classes=tuple(ClassInfo(f"class{i}", "area") for i in range(num_classes)),
        source=source or {"kind": "test"},
        builder_version="test",
        build_time="2026-01-01T00:00:00",
        options={},
    )
    return write_store(path, cov, meta)


@pytest.fixture(scope="session")
def store_factory(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., TileStore]:
    root = tmp_path_factory.mktemp("stores")
    counter = iter(range(10**6))

    def factory(*args: object, **kwargs: object) -> TileStore:
        return make_store(root / f"store{next(counter)}.zarr", *args, **kwargs)  # type: ignore[arg-type]

    return factory


@pytest.fixture(scope="session")
def nus_root(tmp_path_factory: pytest.TempPathFactory, load_generator: Callable[[str], ModuleType]) -> Path:
    return load_generator("nuscenes").generate(tmp_path_factory.mktemp("nuscenes"), SHARED)


@pytest.fixture(scope="session")
def semantic_prior() -> np.ndarray:
    """The real onenorth drivable-area prior, uint8[20250, 15856] (10 px/m, row 0 north)."""
    img = cv2.imread(str(PRIOR_PNG), cv2.IMREAD_GRAYSCALE)
    assert img is not None, PRIOR_PNG
    return img


@pytest.fixture(scope="session")
def onenorth_store(tmp_path_factory: pytest.TempPathFactory, semantic_prior: np.ndarray) -> TileStore:
    """A 1-class (drivable area) store at 0.25 m/px cut from the real prior: 400 m around the demo pose."""
    h = semantic_prior.shape[0]
    c0, r0, side = 2110, h - 13810, 4000  # pixel window (multiples of 10 px = 1 m), x 211..611 m, y 1381..981 m
    window = semantic_prior[r0 : r0 + side, c0 : c0 + side]
    cov = cv2.resize(window, (1600, 1600), interpolation=cv2.INTER_AREA)[None]
    grid = Grid(c0 / 10.0, (h - r0) / 10.0, 0.25, 1600, 1600)
    meta = StoreMetadata(
        crs=ONENORTH_CRS,
        grid=grid,
        classes=(ClassInfo("drivable_area", "area"),),
        source={"kind": "nuscenes", "map_name": "singapore-onenorth", "path": str(PRIOR_PNG)},
        builder_version="test",
        build_time="2026-01-01T00:00:00",
        options={},
    )
    return write_store(tmp_path_factory.mktemp("onenorth") / "onenorth.zarr", np.ascontiguousarray(cov), meta)


@pytest.fixture(scope="session")
def kitti_root(tmp_path_factory: pytest.TempPathFactory, load_generator: Callable[[str], ModuleType]) -> Path:
    return load_generator("kitti").generate(
        tmp_path_factory.mktemp("kitti"), SHARED, num_frames=12, missing_images=(7,), corrupt_packets=(9,)
    )


@pytest.fixture(scope="session")
def kitti_long_root(tmp_path_factory: pytest.TempPathFactory, load_generator: Callable[[str], ModuleType]) -> Path:
    """All 108 real timestamps (≈107 m of driving), an image every 10th frame."""
    return load_generator("kitti").generate(
        tmp_path_factory.mktemp("kitti_long"), SHARED, num_frames=108, image_step=10
    )


@pytest.fixture(scope="session")
def kitti_store(store_factory: Callable[..., TileStore]) -> TileStore:
    # UTM 32N around the real first packet (Karlsruhe): 458636 E, 5429278 N
    return store_factory(UTM32, (458400.0, 5429050.0, 458850.0, 5429500.0), 0.5, 3)
