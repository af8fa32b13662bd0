"""A build's durability: its blocks are written without an fsync each, the file system is synced once
before the store takes its name, and an interrupted build resumes only in the boot that wrote it."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from uvilar.maps import build as build_module
from uvilar.maps.blocks import BlockTask, rasterize_block
from uvilar.maps.build import build_store
from uvilar.maps.osm import OsmSource
from uvilar.maps.store import TileStore, open_store


@pytest.fixture
def berlin(data_dir: Path) -> Path:
    return data_dir / "osm" / "berlin-siegessaeule.osm.gz"


def _pixels(store: TileStore) -> np.ndarray[Any, Any]:
    g = store.grid
    return store.read(0, 0, g.height_px, g.width_px)


def _count(monkeypatch: pytest.MonkeyPatch, module: Any, name: str) -> dict[str, int]:
    """Count the calls of ``module.name`` (which still runs)."""
    calls = {"n": 0}
    real = getattr(module, name)

    def counted(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, counted)
    return calls


def _boot(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, boot: str | None) -> None:
    """Make the build see boot id ``boot`` (None: a system without one)."""
    path = tmp_path / f"boot_id-{boot}"
    if boot is not None:
        path.write_text(boot + "\n")
    monkeypatch.setattr(build_module, "BOOT_ID_FILE", path)


def test_blocks_are_synced_once_not_fsynced_each(berlin: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _boot(monkeypatch, tmp_path, None)  # no boot id: every file fsynced as it is written
    durable = build_store(OsmSource(berlin), tmp_path / "durable.zarr", quiet=True, resolution_m=0.5)
    shards = durable.metadata.stats["shards_written"]
    assert shards >= 4

    _boot(monkeypatch, tmp_path, "a")
    fsyncs = _count(monkeypatch, os, "fsync")
    syncs = _count(monkeypatch, build_module, "sync_filesystem")
    build_store(OsmSource(berlin), tmp_path / "synced.zarr", quiet=True, resolution_m=0.5)
    assert syncs["n"] == 1
    # the lock, the state and the folder renames only: not one per shard (4 files a block) as before
    assert fsyncs["n"] < shards
    np.testing.assert_array_equal(_pixels(open_store(tmp_path / "synced.zarr")), _pixels(open_store(durable.path)))


def _interrupt_second_block(monkeypatch: pytest.MonkeyPatch) -> None:
    real = rasterize_block
    calls = {"n": 0}

    def flaky(task: BlockTask) -> dict[str, Any]:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(build_module, "rasterize_block", flaky)


@pytest.mark.parametrize(("second_boot", "redone"), [("a", "all but one"), ("b", "all")])
def test_interrupted_build_resumes_only_in_its_boot(
    berlin: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, second_boot: str, redone: str
) -> None:
    _boot(monkeypatch, tmp_path, "a")
    every = _count(monkeypatch, build_module, "rasterize_block")
    reference = build_store(OsmSource(berlin), tmp_path / "ref.zarr", quiet=True)
    blocks = every["n"]
    assert blocks >= 2
    monkeypatch.undo()
    out = tmp_path / "s.zarr"
    _boot(monkeypatch, tmp_path, "a")
    _interrupt_second_block(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        build_store(OsmSource(berlin), out, quiet=True)
    assert len(list((tmp_path / "s.zarr.partial" / "_done").glob("*.json"))) == 1
    monkeypatch.undo()

    # the same boot: the finished block is kept; a new boot (a power cut since): its unsynced files may
    # be torn, so every block is drawn again
    _boot(monkeypatch, tmp_path, second_boot)
    drawn = _count(monkeypatch, build_module, "rasterize_block")
    result = build_store(OsmSource(berlin), out, quiet=True)
    assert not result.reused
    assert drawn["n"] == (blocks - 1 if redone == "all but one" else blocks)
    np.testing.assert_array_equal(_pixels(open_store(out)), _pixels(open_store(reference.path)))
