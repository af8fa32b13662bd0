"""Tiny run configurations for the engine and CLI tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
import yaml

TINY_RUN = {
    "model": {"name": "uvilar", "config": {
        "backbone_blocks": [1, 1, 1, 1], "backbone_width": 8, "dim": 16, "bev_x_range_m": [0.0, 12.0],
        "bev_y_range_m": [-6.0, 6.0], "pillar_heights_m": [0.0, 1.0], "map_width": 8, "fusion_heads": 2,
        "la_window_px": 4, "la_points": 8, "la_dim": 8, "pose_range_m": 4.0, "pose_range_deg": 4.0,
        "pose_bins_xy": 9, "pose_bins_yaw": 5, "cand_xy": 5, "cand_yaw": 3}},
    "train": {"epochs": 2, "batch_size": 2, "lr": 1.0e-3, "warmup_steps": 1, "checkpoint_every_steps": 1,
              "num_workers": 0},
    "data": {"image_size": [32, 64], "map_resolution_m": 0.5},
}


@pytest.fixture
def tiny_yaml(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY_RUN))
    return path


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
