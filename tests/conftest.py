"""Shared test fixtures: the real data in ../shared/data, small OSM files from OPL text, the
committed test-data generators (:func:`load_generator`) and the tiny U-ViLAR run configuration
of every test that trains (:func:`tiny_run_config`)."""

from __future__ import annotations

import copy
import importlib.util
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = (REPO / ".." / "shared" / "data").resolve()
OSM = DATA / "osm"

# a U-ViLAR small enough for CPU tests (every component switched on), trained on 32×64 images
TINY_RUN: dict[str, Any] = {
    "model": {
        "name": "uvilar",
        "config": {
            "backbone_blocks": [1, 1, 1, 1],
            "backbone_width": 8,
            "dim": 16,
            "bev_x_range_m": [0.0, 12.0],
            "bev_y_range_m": [-6.0, 6.0],
            "pillar_heights_m": [0.0, 1.0],
            "map_width": 8,
            "fusion_heads": 2,
            "la_window_px": 4,
            "la_points": 8,
            "la_dim": 8,
            "pose_range_m": 4.0,
            "pose_range_deg": 4.0,
            "pose_bins_xy": 9,
            "pose_bins_yaw": 5,
            "cand_xy": 5,
            "cand_yaw": 3,
        },
    },
    "train": {
        "epochs": 1,
        "batch_size": 2,
        "lr": 1.0e-3,
        "warmup_steps": 1,
        "checkpoint_every_steps": 1,
        "num_workers": 0,
    },
    "data": {"image_size": [32, 64], "map_resolution_m": 0.5},
}


def tiny_run_config(
    *, train: dict[str, Any] | None = None, data: dict[str, Any] | None = None, **model: Any
) -> dict[str, Any]:
    """A fresh copy of :data:`TINY_RUN` (the ``--config`` of the tests that train): ``train`` and
    ``data`` keys update those sections, other keywords the model's config (``None`` drops a key)."""
    run = copy.deepcopy(TINY_RUN)
    run["train"].update(train or {})
    run["data"].update(data or {})
    run["model"]["config"].update(model)
    run["model"]["config"] = {k: v for k, v in run["model"]["config"].items() if v is not None}
    return run


@cache
def load_generator(name: str) -> ModuleType:
    """The committed generator ``tests/data/<name>/generate.py``, imported by path (its folder
    name would otherwise shadow the real package, e.g. ``nuscenes``); imported once per name."""
    path = REPO / "tests" / "data" / name / "generate.py"
    spec = importlib.util.spec_from_file_location(f"uvilar_test_generate_{name}", path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pbf_block_starts(data: bytes) -> list[int]:
    """Offsets where the blocks of an OSM PBF begin: each is a 4-byte length, a BlobHeader (field
    3, a varint, is the blob's size) and the blob."""

    def varint(buf: bytes, i: int) -> tuple[int, int]:
        value = shift = 0
        while True:
            byte = buf[i]
            i += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                return value, i

    starts, pos = [], 0
    while pos < len(data):
        starts.append(pos)
        n = int.from_bytes(data[pos : pos + 4], "big")
        header, i, size = data[pos + 4 : pos + 4 + n], 0, 0
        while i < len(header):
            key, i = varint(header, i)
            value, i = varint(header, i)
            if key & 7 == 2:  # a string field: value is its length
                i += value
            elif key >> 3 == 3:
                size = value
        pos += 4 + n + size
    return starts


@pytest.fixture(name="pbf_block_starts", scope="session")
def _pbf_block_starts() -> Callable[[bytes], list[int]]:
    """:func:`pbf_block_starts` for tests (a fixture: test modules do not import each other)."""
    return pbf_block_starts


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """torch on one thread during the test (restored after): the tests' tiny models lose more to
    thread hand-offs than they gain (several times slower on a loaded 2-core machine)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(name="load_generator", scope="session")
def _load_generator() -> Callable[[str], ModuleType]:
    """:func:`load_generator`: ``load_generator("kitti").generate(out, shared, ...)``."""
    return load_generator


@pytest.fixture(name="tiny_run_config", scope="session")
def _tiny_run_config() -> Callable[..., dict[str, Any]]:
    """:func:`tiny_run_config`: ``tiny_run_config(train={"epochs": 2})`` → a run configuration dict."""
    return tiny_run_config


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"real test data not found at {DATA}: clone the repo next to shared/")
    return DATA


@pytest.fixture
def opl_file(tmp_path: Path) -> Callable[[str], Path]:
    """Write OSM data given as OPL text (one object per line) to a file osmium reads."""
    counter = iter(range(1_000_000))

    def make(text: str) -> Path:
        p = tmp_path / f"input{next(counter)}.opl"
        p.write_text("\n".join(line.strip() for line in text.strip().splitlines()) + "\n")
        return p

    return make


@pytest.fixture(scope="session")
def release_check_set(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The released weights' fixed held-out check subset (:func:`uvilar.release.check_set`), made once."""
    from uvilar.release import check_set

    return check_set(data_dir, tmp_path_factory.mktemp("release-check"))
