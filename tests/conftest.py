"""Shared test fixtures: the real data in ../shared/data and small OSM files from OPL text."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = (REPO / ".." / "shared" / "data").resolve()
OSM = DATA / "osm"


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
