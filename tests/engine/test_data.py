"""A training run's validation split: opened, or the reason there is none (training goes on without)."""

from __future__ import annotations

from pathlib import Path

import pytest

from uvilar.engine.data import open_validation
from uvilar.errors import UsageError
from uvilar.sim.synthetic import SyntheticLocalizationDataset, export_sample_set


@pytest.fixture(scope="module")
def sample_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    ds = SyntheticLocalizationDataset(num_samples=4, image_hw=(32, 64), crop_size_m=32.0, seed=5)
    return export_sample_set(ds, tmp_path_factory.mktemp("synthetic"), {"train": range(3), "val": range(3, 4)})


def test_the_validation_split_of_the_training_set(sample_set: Path) -> None:
    val_set, why_not = open_validation(str(sample_set), "val")
    assert why_not is None and val_set is not None and len(val_set) == 1  # type: ignore[arg-type]


def test_a_missing_split_is_a_reason_not_an_error(sample_set: Path, tmp_path: Path) -> None:
    val_set, why_not = open_validation(str(sample_set), "test")
    assert val_set is None and why_not is not None and "['test'] not in sample set" in str(why_not)
    val_set, why_not = open_validation(str(sample_set), "val", val_spec=str(tmp_path / "none"))
    assert val_set is None and "does not exist" in str(why_not)


def test_store_overrides_describe_only_the_training_set(sample_set: Path) -> None:
    val_set, why_not = open_validation(str(sample_set), "val", stores={"elsewhere": "x"})
    assert val_set is None and isinstance(why_not, UsageError) and "no store 'elsewhere'" in str(why_not)
    val_set, why_not = open_validation("synthetic:2", "val", val_spec=str(sample_set), stores={"elsewhere": "x"})
    assert why_not is None and val_set is not None
