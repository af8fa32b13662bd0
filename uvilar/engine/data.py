"""Resolve a ``--data`` argument to a dataset and its collate function.

* ``PATH`` — a sample set written by the dataset tools, read with
  ``uvilar.datasets.loader.LocalizationDataset(PATH, split=...)`` and its ``collate``.
* ``synthetic:N[:CAMERAS]`` — :class:`~uvilar.engine.synthetic.SyntheticLocalizationDataset`
  with N samples (and 1 or 6 cameras): a smoke test that needs no data on disk. Each split
  (``train``, ``val``, ``test``) uses its own seed.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from uvilar.batch import Batch
from uvilar.engine.config import DataConfig
from uvilar.engine.synthetic import SyntheticConfig, SyntheticLocalizationDataset, collate
from uvilar.errors import UsageError, UvilarError

SPLIT_SEEDS = {"train": 0, "val": 1, "test": 2}


def open_dataset(
    spec: str, split: str, data: DataConfig | None = None, training: bool = False
) -> tuple[Dataset[Any], Callable[[list[Any]], Batch]]:
    """(dataset, collate) for ``--data`` and a split; ``training`` turns on the configured augmentation."""
    data = data or DataConfig()
    if spec.startswith("synthetic:"):
        parts = spec.split(":")[1:]
        try:
            n = int(parts[0])
            cams = int(parts[1]) if len(parts) > 1 else 1
        except (ValueError, IndexError) as e:
            raise UsageError(f"bad --data {spec!r}; write synthetic:N or synthetic:N:CAMERAS, e.g. synthetic:32:6") from e
        cfg = SyntheticConfig(num_samples=n, num_cameras=cams, image_hw=data.image_size, seed=SPLIT_SEEDS.get(split, 3),
                              map_resolution_m=data.map_resolution_m or 0.5)
        return SyntheticLocalizationDataset(cfg), collate
    path = Path(spec)
    if not path.exists():
        raise UvilarError(f"--data {path} does not exist; give a sample set directory or synthetic:N")
    try:
        loader = importlib.import_module("uvilar.datasets.loader")
    except ImportError as e:
        raise UvilarError(f"cannot read sample sets: uvilar.datasets.loader is unavailable ({e})") from e
    dataset = loader.LocalizationDataset(
        path, split=split, image_size=data.image_size, map_resolution_m=data.map_resolution_m,
        max_cameras=data.max_cameras, train_augment=training and data.train_augment,
        augment_strength=data.augment_strength)
    if len(dataset) == 0:
        raise UvilarError(f"split {split!r} of {path} is empty; choose a split the set has (see its manifest.json)")
    return dataset, loader.collate
