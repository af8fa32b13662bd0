"""Tile stores built from real OSM data, shared by the store-reading tests."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from uvilar.maps.build import build_store
from uvilar.maps.osm import OsmSource
from uvilar.maps.store import TileStore, open_store


@pytest.fixture(scope="session")
def berlin_store(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> TileStore:
    """The Siegessäule extract (13 classes, 1 km², 0.25 m/px), built by the real builder."""
    out = tmp_path_factory.mktemp("berlin") / "berlin.zarr"
    build_store(OsmSource(data_dir / "osm" / "berlin-siegessaeule.osm.gz"), out, quiet=True)
    return open_store(out)


def as_version_1(store: Path, out: Path) -> Path:
    """A copy of a format-2 store in the format-1 layout: coverage and overview only, no
    level list, zstd frames as they are (format 1 wrote none; readers accept both)."""
    shutil.copytree(store, out)
    for name in ("coverage_2x", "coverage_4x"):
        shutil.rmtree(out / name)
    meta_file = out / "zarr.json"
    doc = json.loads(meta_file.read_text())
    attrs = doc["attributes"]["uvilar"]
    attrs["format_version"] = 1
    del attrs["levels"]
    meta_file.write_text(json.dumps(doc))
    return out
