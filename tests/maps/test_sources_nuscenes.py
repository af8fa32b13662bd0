"""The nuScenes map expansion as a registered source: ``--source nuscenes DATAROOT --source-option
map=NAME`` builds the store ``--nuscenes DATAROOT --map NAME`` builds, and takes ``--around``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from uvilar.cli.main import main

from uvilar.maps.store import SHARD_PX, open_store

MAP = "singapore-onenorth"


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory, load_generator: Callable[[str], ModuleType]) -> Path:
    pytest.importorskip("nuscenes")
    out = tmp_path_factory.mktemp("nuscenes")
    load_generator("nuscenes_map").generate(out, MAP, size_m=300.0, seed=0, origin_m=(200.0, 150.0), rotation_deg=17.0)
    return out


def test_the_source_and_the_old_flags_build_the_same_store(root: Path, tmp_path: Path) -> None:
    old, new = tmp_path / "old.zarr", tmp_path / "new.zarr"
    assert main(["maps", "build", "--nuscenes", str(root), "--map", MAP, "--out", str(old), "-q"]) == 0
    args = ["maps", "build", str(root), "--source", "nuscenes", "--source-option", f"map={MAP}"]
    assert main([*args, "--out", str(new), "-q"]) == 0
    a, b = open_store(old), open_store(new)
    assert a.grid == b.grid and a.class_names == b.class_names and a.crs == b.crs
    g = a.grid
    assert np.array_equal(a.read(0, 0, g.height_px, g.width_px), b.read(0, 0, g.height_px, g.width_px))
    assert b.metadata.source["kind"] == a.metadata.source["kind"]


def test_a_corridor_of_a_nuscenes_map(root: Path, tmp_path: Path) -> None:
    full = tmp_path / "full.zarr"
    assert (
        main(["maps", "build", "--nuscenes", str(root), "--map", MAP, "--out", str(full), "--resolution", "0.05", "-q"])
        == 0
    )
    (tmp_path / "xy.csv").write_text("x,y\n200,150\n")  # the map frame's metres
    part = tmp_path / "part.zarr"
    args = ["maps", "build", str(root), "--source", "nuscenes", "--source-option", f"map={MAP}", "--resolution", "0.05"]
    assert main([*args, "--around", str(tmp_path / "xy.csv"), "--radius-m", "20", "--out", str(part), "-q"]) == 0
    a, b = open_store(full), open_store(part)
    assert b.coverage is not None and len(b.coverage) < len(a.metadata.stats["shards"])
    assert b.covers(200.0, 150.0) and SHARD_PX * 0.05 == 102.4
    assert np.array_equal(a.crop(200.0, 150.0, 0.3, 30.0), b.crop(200.0, 150.0, 0.3, 30.0))
