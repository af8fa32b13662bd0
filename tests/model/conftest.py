"""Tiny model configurations and synthetic batches (seeded, geometrically consistent)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import torch

from uvilar.batch import Batch
from uvilar.datasets.loader import collate
from uvilar.sim.synthetic import SyntheticLocalizationDataset

# a U-ViLAR small enough for CPU tests; every component stays switched on
TINY: dict[str, Any] = {
    "backbone_blocks": (1, 1, 1, 1), "backbone_width": 8, "dim": 16, "bev_resolution_m": 1.0,
    "bev_x_range_m": (0.0, 12.0), "bev_y_range_m": (-6.0, 6.0), "pillar_heights_m": (0.0, 1.0),
    "map_width": 8, "fusion_heads": 2, "la_window_px": 4, "la_points": 8, "la_dim": 8,
    "pose_range_m": 4.0, "pose_range_deg": 4.0, "pose_bins_xy": 9, "pose_bins_yaw": 5,
    "cand_xy": 5, "cand_yaw": 3, "refine_range_m": 1.0, "refine_range_deg": 2.0,
}


def synthetic_batch(n: int = 2, cameras: int = 1, seed: int = 0, hw: tuple[int, int] = (32, 64),
                    crop_size_m: float = 32.0) -> Batch:
    ds = SyntheticLocalizationDataset(num_samples=n, num_cameras=cameras, image_hw=hw, seed=seed,
                                      crop_size_m=crop_size_m, map_resolution_m=0.5, search_radius_m=3.0,
                                      search_yaw_deg=3.0)
    return collate([ds[i] for i in range(n)])


@pytest.fixture(scope="session")
def batch1() -> Batch:
    return synthetic_batch()


@pytest.fixture(scope="session")
def batch6() -> Batch:
    return synthetic_batch(cameras=6, hw=(32, 48))


@pytest.fixture(autouse=True)
def _seed_and_one_thread() -> Iterator[None]:
    """Seeded, and single-threaded: these tiny tensors lose more to thread hand-offs than they
    gain (several times slower on a loaded 2-core machine)."""
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
