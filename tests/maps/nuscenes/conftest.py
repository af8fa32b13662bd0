"""Fixtures: a generated nuScenes map expansion (real schema, loaded by the real devkit)
and the tile store the shared build makes from it."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[3]
SHARED = REPO / ".." / "shared" / "data"
PRIOR_PNG = SHARED / "nuscenes" / "maps" / "53992ee3023e5494b90c316c183be829.png"
DEMO = SHARED / "nuscenes" / "demo_sample.json"
MAP = "singapore-onenorth"
ROTATION_DEG = 17.0  # the generated streets are not aligned with the pixel grid


@pytest.fixture(scope="session")
def generator(load_generator: Callable[[str], ModuleType]) -> ModuleType:
    """``tests/data/nuscenes_map/generate.py`` (the shared loader of tests/conftest.py)."""
    return load_generator("nuscenes_map")


@pytest.fixture(scope="session")
def hd_root(tmp_path_factory: pytest.TempPathFactory, generator: ModuleType) -> Path:
    """A dataroot with a generated 3 × 3-block singapore-onenorth expansion, turned 17°."""
    root = tmp_path_factory.mktemp("nuscenes")
    generator.generate(root, MAP, size_m=300.0, seed=0, origin_m=(200.0, 150.0), rotation_deg=ROTATION_DEG)
    return root


@pytest.fixture(scope="session")
def hd_source(hd_root: Path):  # type: ignore[no-untyped-def]
    from uvilar.maps.nuscenes import NuScenesMapSource

    return NuScenesMapSource(hd_root, MAP)


@pytest.fixture(scope="session")
def hd_store(tmp_path_factory: pytest.TempPathFactory, hd_source):  # type: ignore[no-untyped-def]
    """The store built from ``hd_source`` by the shared pipeline at 0.25 m/px."""
    from uvilar.maps.build import build_store
    from uvilar.maps.store import open_store

    out = tmp_path_factory.mktemp("stores") / "onenorth.zarr"
    build_store(hd_source, out, resolution_m=0.25, quiet=True)
    return open_store(out)
