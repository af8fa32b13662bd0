"""Fixtures of the simulator tests: a real OSM store (Berlin Siegessäule) and hand-made worlds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uvilar.maps.build import build_store
from uvilar.maps.grid import Grid
from uvilar.maps.osm import OsmSource
from uvilar.sim.world import World


@pytest.fixture(scope="session")
def berlin_store(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim-store") / "berlin.zarr"
    build_store(OsmSource(data_dir / "osm" / "berlin-siegessaeule.osm.gz"), out, quiet=True)
    return out


GROUND_RGB = (100, 100, 100)


def flat_world(size_m: float = 100.0, resolution_m: float = 0.5) -> World:
    """An empty grey world centred on the origin: no occluders, uniform ground."""
    grid = Grid(-size_m / 2, size_m / 2, resolution_m, round(size_m / resolution_m), round(size_m / resolution_m))
    h, w = grid.height_px, grid.width_px
    return World(
        grid,
        ["road"],
        np.zeros((h, w, 1), np.uint8),
        np.full((h, w, 3), GROUND_RGB, np.uint8),
        np.full((h, w), np.inf, np.float32),
        np.full((h, w), -np.inf, np.float32),
        np.zeros((h, w, 3), np.uint8),
        {},
    )


def cells(world: World, x0: float, y0: float, x1: float, y1: float) -> tuple[slice, slice]:
    """(rows, cols) slices of the world cells whose centres lie in [x0, x1] × [y0, y1] metres."""
    g = world.grid
    c0, c1 = (
        int(np.ceil((x0 - g.origin_x_m) / g.resolution_m - 0.5)),
        int(np.floor((x1 - g.origin_x_m) / g.resolution_m - 0.5)),
    )
    r0, r1 = (
        int(np.ceil((g.origin_y_m - y1) / g.resolution_m - 0.5)),
        int(np.floor((g.origin_y_m - y0) / g.resolution_m - 0.5)),
    )
    return slice(r0, r1 + 1), slice(c0, c1 + 1)
