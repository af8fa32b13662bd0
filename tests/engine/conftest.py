"""The tiny run configuration of the engine and CLI tests (the shared one of tests/conftest.py,
two epochs)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from uvilar.engine.config import RunConfig


@pytest.fixture
def tiny_run(tiny_run_config: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    """A fresh run configuration dict: the shared tiny U-ViLAR, two epochs."""
    return tiny_run_config(train={"epochs": 2})


@pytest.fixture
def run_config(tiny_run: dict[str, Any]) -> Callable[..., RunConfig]:
    """``run_config(**train_keys)``: the tiny run as a RunConfig, those train keys changed."""

    def make(**train_keys: Any) -> RunConfig:
        d = json.loads(json.dumps(tiny_run))
        d["train"].update(train_keys)
        return RunConfig.from_dict(d)

    return make


@pytest.fixture
def tiny_yaml(tmp_path: Path, tiny_run: dict[str, Any]) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(tiny_run))
    return path


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread: None) -> None:
    """Every engine test runs torch on one thread (:func:`one_torch_thread`)."""
