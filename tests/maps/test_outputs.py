"""Output paths: --force replaces only a store uvilar wrote, whole, swapped in at once."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from uvilar.errors import UvilarError
from uvilar.io import move_into_place
from uvilar.maps.build import build_store
from uvilar.maps.osm import OsmSource
from uvilar.maps.outputs import (
    check_out_parent,
    check_replaceable,
    is_uvilar_store,
)
from uvilar.maps.store import open_store

ROAD = """
n1 v1 x7.4200 y43.7300
n2 v1 x7.4300 y43.7300
w1 v1 Thighway=residential Nn1,n2
"""


def test_force_replaces_the_old_store_whole(opl_file: Callable[[str], Path], tmp_path: Path) -> None:
    src = opl_file(ROAD)
    out = tmp_path / "s.zarr"
    build_store(OsmSource(src), out, quiet=True, resolution_m=0.5)
    marker = out / "coverage" / "zarr.json"
    old_inode = marker.stat().st_ino
    result = build_store(OsmSource(src), out, quiet=True, resolution_m=0.25, force=True)
    assert not result.reused and open_store(out).resolution_m == 0.25
    assert marker.stat().st_ino != old_inode  # a new tree, not the old one rewritten in place
    assert sorted(p.name for p in tmp_path.iterdir()) == [src.name, "s.zarr"]  # no .partial / .ready / .old
    assert not (out / "lock.json").exists() and not (out / "build.json").exists()


def test_an_empty_folder_is_built_into(opl_file: Callable[[str], Path], tmp_path: Path) -> None:
    out = tmp_path / "s.zarr"
    out.mkdir()
    build_store(OsmSource(opl_file(ROAD)), out, quiet=True)
    assert is_uvilar_store(out) and open_store(out).metadata.complete


def test_check_replaceable(tmp_path: Path) -> None:
    src = tmp_path / "in" / "x.osm.pbf"
    src.parent.mkdir()
    src.write_bytes(b"pbf")
    check_replaceable(tmp_path / "new.zarr", [src])  # nothing there
    with pytest.raises(UvilarError, match="is an input of this build"):
        check_replaceable(src, [src])
    with pytest.raises(UvilarError, match=r"holds x\.osm\.pbf, which is an input"):
        check_replaceable(tmp_path, [src])
    store = tmp_path / "s.zarr"
    store.mkdir()
    (store / "zarr.json").write_text(json.dumps({"attributes": {"uvilar": {"format_version": 2}}}))
    check_replaceable(store, [src])
    (store / "mine.txt").write_text("x")
    with pytest.raises(UvilarError, match=r"also holds mine\.txt"):
        check_replaceable(store, [src])


def test_check_out_parent_refuses_a_file_on_the_way(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(UvilarError, match=r"lies under .*/f, which is a file"):
        check_out_parent(tmp_path / "f" / "a" / "b.zarr")
    check_out_parent(tmp_path / "a" / "b" / "c.zarr")
    assert (tmp_path / "a" / "b").is_dir()


def test_move_into_place_swaps_folders(tmp_path: Path) -> None:
    old, new = tmp_path / "out", tmp_path / "new"
    for folder, value in ((old, 1), (new, 2)):
        folder.mkdir()
        np.save(folder / "v.npy", np.array([value]))
    move_into_place(new, old)
    assert np.load(old / "v.npy")[0] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
