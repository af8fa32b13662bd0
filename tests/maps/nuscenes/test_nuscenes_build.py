"""The nuScenes source through the shared build: worker processes, reuse, atomic output."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uvilar.maps.build import build_store
from uvilar.maps.nuscenes import NuScenesMapSource
from uvilar.maps.store import TileStore, open_store


def test_worker_processes_build_the_same_store_and_reuse_it(
    tmp_path: Path, hd_source: NuScenesMapSource, hd_store: TileStore
) -> None:
    out = tmp_path / "w2.zarr"
    first = build_store(hd_source, out, resolution_m=0.25, workers=2, quiet=True)
    assert not first.reused and not (tmp_path / "w2.zarr.partial").exists()
    store = open_store(out)
    assert store.grid == hd_store.grid
    g = store.grid
    assert np.array_equal(store.read(0, 0, g.height_px, g.width_px), hd_store.read(0, 0, g.height_px, g.width_px))
    again = build_store(hd_source, out, resolution_m=0.25, quiet=True)
    assert again.reused
    stats = store.metadata.stats
    assert stats["features"] == sum(1 for _ in hd_source.features())
    assert all(stats["pixels_per_class"][c.name] > 0 for c in hd_source.classes)
