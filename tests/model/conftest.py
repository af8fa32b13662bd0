"""The tiny U-ViLAR (the shared one of tests/conftest.py) and synthetic batches (seeded,
geometrically consistent)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
import torch

from uvilar.batch import Batch
from uvilar.datasets.loader import collate
from uvilar.model.uvilar_model import UViLAR, UViLARConfig
from uvilar.sim.synthetic import SyntheticLocalizationDataset


@pytest.fixture(scope="session")
def tiny_config(tiny_run_config: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    """The tiny U-ViLAR's config for the 4-class synthetic maps at 0.5 m/px, with fixed
    refinement ranges (the defaults follow the histogram bins)."""
    return {
        **tiny_run_config()["model"]["config"],
        "bev_resolution_m": 1.0,
        "refine_range_m": 1.0,
        "refine_range_deg": 2.0,
        "in_channels": 4,
        "map_resolution_m": 0.5,
    }


@pytest.fixture
def tiny(tiny_config: dict[str, Any]) -> Callable[..., UViLAR]:
    """``tiny(**changes)``: a tiny U-ViLAR, ``changes`` replacing config keys."""
    return lambda **changes: UViLAR(UViLARConfig.from_dict({**tiny_config, **changes}))


def synthetic_batch(
    n: int = 2, cameras: int = 1, seed: int = 0, hw: tuple[int, int] = (32, 64), crop_size_m: float = 32.0
) -> Batch:
    ds = SyntheticLocalizationDataset(
        num_samples=n,
        num_cameras=cameras,
        image_hw=hw,
        seed=seed,
        crop_size_m=crop_size_m,
        map_resolution_m=0.5,
        search_radius_m=3.0,
        search_yaw_deg=3.0,
    )
    return collate([ds[i] for i in range(n)])


@pytest.fixture(scope="session")
def batch1() -> Batch:
    return synthetic_batch()


@pytest.fixture(scope="session")
def batch6() -> Batch:
    return synthetic_batch(cameras=6, hw=(32, 48))


@pytest.fixture(autouse=True)
def _seed_and_one_thread(one_torch_thread: None) -> None:
    """Seeded, and single-threaded (:func:`one_torch_thread`)."""
    torch.manual_seed(0)
