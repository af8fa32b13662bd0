"""Defaults that follow the machine: worker counts are the CPUs this process may use."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from uvilar.cli.main import build_parser, main

from uvilar.system import usable_cpus

# four roads about 600 m apart: four 512 m blocks at 0.25 m/px
ROADS = "\n".join(
    f"n{k}1 v1 x{7.42 + dx:.4f} y{43.73 + dy:.4f}\nn{k}2 v1 x{7.4205 + dx:.4f} y{43.73 + dy:.4f}\n"
    f"w{k} v1 Thighway=residential Nn{k}1,n{k}2"
    for k, (dx, dy) in enumerate([(0, 0), (0.008, 0), (0, 0.006), (0.008, 0.006)])
)


def _affinity(monkeypatch: pytest.MonkeyPatch, cpus: Iterable[int]) -> None:
    mask = set(cpus)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: mask, raising=False)


def test_usable_cpus_is_the_affinity_mask_not_the_host(monkeypatch: pytest.MonkeyPatch) -> None:
    _affinity(monkeypatch, {0, 5, 9})
    assert usable_cpus() == 3
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)  # macOS, Windows
    monkeypatch.setattr(os, "cpu_count", lambda: 6)
    assert usable_cpus() == 6
    monkeypatch.setattr(os, "cpu_count", lambda: None)
    assert usable_cpus() == 1


def test_cli_worker_defaults_follow_the_affinity(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _affinity(monkeypatch, range(3))
    parser = build_parser()
    assert parser.parse_args(["maps", "build", "x.osm"]).workers is None  # resolved by the library
    assert parser.parse_args(["datasets", "simulate", "--store", "s", "--out", "o"]).workers is None
    for command in (["maps", "build"], ["datasets", "simulate"]):
        with pytest.raises(SystemExit):
            parser.parse_args([*command, "--help"])
        assert "the 3 CPUs this process may use" in " ".join(capsys.readouterr().out.split())


class _RecordingPool(ThreadPoolExecutor):
    """Stands in for the spawned process pool: records its size, runs tasks in threads."""

    sizes: ClassVar[list[int]] = []

    def __init__(self, max_workers: int, mp_context: Any = None, initializer: Any = None, initargs: Any = ()) -> None:
        _RecordingPool.sizes.append(max_workers)
        # the pool's initializer (the workers' die-with-parent watch) is a process's: threads do not run it
        super().__init__(max_workers)


def test_maps_build_uses_every_usable_cpu_but_no_more_than_the_blocks(
    opl_file: Callable[[str], Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import uvilar.workers
    from uvilar.maps import build as build_module
    from uvilar.maps.store import open_store

    monkeypatch.setattr(uvilar.workers, "ProcessPoolExecutor", _RecordingPool)
    _RecordingPool.sizes = []
    src = str(opl_file(ROADS))

    def build(name: str, *flags: str) -> None:
        assert main(["maps", "build", src, "--out", str(tmp_path / name), "-q", *flags]) == 0

    _affinity(monkeypatch, range(3))
    build("three.zarr")
    assert _RecordingPool.sizes == [3]  # the CLI's default: the 3 CPUs of the affinity mask
    _affinity(monkeypatch, range(16))
    build("many.zarr")
    assert _RecordingPool.sizes == [3, 4]  # 16 CPUs, 4 blocks: 4 processes
    build("one.zarr", "--workers", "1")
    assert _RecordingPool.sizes == [3, 4]  # built in this process
    a, b = open_store(tmp_path / "three.zarr"), open_store(tmp_path / "one.zarr")
    assert a.metadata.stats["shards_written"] == 4
    np.testing.assert_array_equal(
        a.read(0, 0, a.grid.height_px, a.grid.width_px), b.read(0, 0, b.grid.height_px, b.grid.width_px)
    )
    # the library keeps building in-process unless asked (workers=None: every usable CPU)
    from uvilar.maps.osm import OsmSource

    build_module.build_store(OsmSource(src), tmp_path / "lib.zarr", quiet=True)
    assert _RecordingPool.sizes == [3, 4]
