"""Resolve a ``--data`` argument to a dataset and its collate function.

* ``PATH`` — a sample set written by the dataset tools, read with
  ``uvilar.datasets.loader.LocalizationDataset(PATH, split=...)`` and its ``collate``;
  ``stores`` (``--store KEY=PATH``) and ``data_root`` (``--data-root DIR``) replace the store
  paths and the image root the set recorded (a set moved to another machine).
* ``synthetic:N[:CAMERAS]`` — :class:`~uvilar.sim.synthetic.SyntheticLocalizationDataset`
  with N samples (and 1 or 6 cameras): a smoke test that needs no data on disk. Each split
  (``train``, ``val``, ``test``) uses its own seed.

:func:`open_validation` opens a training run's validation split, or says why there is none.
:func:`image_control` wraps either for the image-blind evaluation controls (``--images zero|shuffle``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from uvilar.batch import Batch
from uvilar.datasets.loader import LocalizationDataset, collate, require_ground_truth
from uvilar.datasets.prepare import DEFAULT_STORE
from uvilar.datasets.samples import read_ground_truth, read_manifest
from uvilar.engine.config import DataConfig
from uvilar.errors import UsageError, UvilarError
from uvilar.sim.synthetic import SyntheticConfig, SyntheticLocalizationDataset

SPLIT_SEEDS = {"train": 0, "val": 1, "test": 2}


def set_stores(path: Path, stores: Mapping[str, str | Path]) -> dict[str, str | Path]:
    """``--store`` overrides checked against the stores the set at ``path`` records: a bare PATH
    (key ``default``) replaces the set's only store; a key the set does not have is refused."""
    manifest = read_manifest(path)
    bare = DEFAULT_STORE  # the key `--store PATH` gets
    recorded = sorted(manifest.get("stores", {}))
    out: dict[str, str | Path] = {}
    for key, value in stores.items():
        if key not in recorded and key == bare:
            if len(recorded) != 1:
                raise UsageError(
                    f"--store {value}: {path} uses {len(recorded)} stores ({', '.join(recorded)}); "
                    "say which with --store KEY=PATH"
                )
            key = recorded[0]
        elif key not in recorded:
            raise UsageError(
                f"--store {key}={value}: {path} has no store {key!r}; its stores are {', '.join(recorded) or '(none)'}"
            )
        out[key] = value
    return out


def open_dataset(
    spec: str,
    split: str,
    data: DataConfig | None = None,
    training: bool = False,
    stores: Mapping[str, str | Path] | None = None,
    data_root: str | Path | None = None,
) -> tuple[Dataset[Any], Callable[[list[Any]], Batch]]:
    """(dataset, collate) for ``--data`` and a split; ``training`` turns on the configured augmentation.

    ``stores`` (store key → path or URL) and ``data_root`` override where a sample set's tile stores
    and images are (see :func:`set_stores`)."""
    data = data or DataConfig()
    if spec.startswith("synthetic:"):
        if stores or data_root is not None:
            raise UsageError("--store and --data-root apply to a sample set directory, not to synthetic:N data")
        parts = spec.split(":")[1:]
        try:
            n = int(parts[0])
            cams = int(parts[1]) if len(parts) > 1 else 1
        except (ValueError, IndexError) as e:
            raise UsageError(
                f"bad --data {spec!r}; write synthetic:N or synthetic:N:CAMERAS, e.g. synthetic:32:6"
            ) from e
        cfg = SyntheticConfig(
            num_samples=n,
            num_cameras=cams,
            image_hw=data.image_size,
            seed=SPLIT_SEEDS.get(split, 3),
            map_resolution_m=data.map_resolution_m or 0.5,
        )
        return SyntheticLocalizationDataset(cfg), collate
    if "://" in spec:  # a URL: stores may be remote (--store s3://…), a set's table and images are local
        raise UvilarError(
            f"--data {spec}: a sample set is read from a local folder, not a URL; copy it to this "
            "machine (e.g. aws s3 sync) and give its path (its stores may stay remote: --store KEY=URL)"
        )
    path = Path(spec)
    if not path.exists():
        raise UvilarError(f"--data {path} does not exist; give a sample set directory or synthetic:N")
    if data_root is not None and not Path(data_root).is_dir():
        raise UvilarError(
            f"--data-root {data_root} is not a directory; give the folder the set's image paths are relative to"
        )
    dataset = LocalizationDataset(
        path,
        split=split,
        image_size=data.image_size,
        map_resolution_m=data.map_resolution_m,
        max_cameras=data.max_cameras,
        train_augment=training and data.train_augment,
        augment_strength=data.augment_strength,
        stores=set_stores(path, stores) if stores else None,
        data_root=data_root,
    )
    if len(dataset) == 0:
        raise UvilarError(f"split {split!r} of {path} is empty; choose a split the set has (see its manifest.json)")
    return dataset, collate


def ground_truth_of(spec: str, split: str, where: str) -> dict[str, NDArray[np.float64] | None]:
    """frame id → ground-truth pose (x_m, y_m, yaw_rad) or None, of every frame of ``split`` of ``spec``
    (a sample set directory or ``synthetic:N[:CAMERAS]``, as ``--data``): what predictions are scored
    against. ``where`` names where ``spec`` came from in errors (``--data``, ``PRED/meta.json``)."""
    if spec.startswith("synthetic:"):
        dataset, _ = open_dataset(spec, split)
        assert isinstance(dataset, SyntheticLocalizationDataset)
        return {dataset.frame_id(i): dataset.ground_truth(i) for i in range(len(dataset))}
    path = Path(spec)
    if "://" in spec or not path.is_dir():
        raise UvilarError(
            f"{where}: the sample set {spec} the predictions were made on is not a folder here; "
            "evaluate on this machine with the set in place (or predict again with --checkpoint and "
            "--data SET)"
        )
    return read_ground_truth(path, split)


def open_validation(
    spec: str,
    split: str,
    data: DataConfig | None = None,
    val_spec: str | None = None,
    stores: Mapping[str, str | Path] | None = None,
    data_root: str | Path | None = None,
) -> tuple[Dataset[Any] | None, UvilarError | None]:
    """The validation split of a training run, or why there is none: (dataset, None) or (None, error).

    ``val_spec`` (``--val-data``) is the set to validate on, default ``spec`` (``--data``); ``stores``
    and ``data_root`` describe ``spec``'s set and apply only when validating on it. A split that cannot
    be opened (missing, empty) or has frames without ground truth gives the error instead of raising:
    training then runs without validation (``best.pt`` is the latest state)."""
    same = val_spec is None  # --store / --data-root describe --data's set
    try:
        val_set, _ = open_dataset(
            val_spec or spec, split, data, stores=stores if same else None, data_root=data_root if same else None
        )
        require_ground_truth(val_set, "validation")
    except UvilarError as e:
        return None, e
    return val_set, None


IMAGE_MODES = ("real", "zero", "shuffle")


def derangement(n: int, seed: int) -> list[int]:
    """A seeded uniformly random permutation of ``range(n)`` without fixed points (``p[i] != i``)."""
    if n < 2:
        raise UsageError(f"--images shuffle needs at least 2 frames, the split has {n}")
    rng = np.random.default_rng(seed)
    while True:  # rejection: a random permutation is a derangement with probability ≈ 1/e
        p = rng.permutation(n)
        if not np.any(p == np.arange(n)):
            return [int(v) for v in p]


class ImageControlDataset(Dataset[dict[str, Any]]):
    """Image-blind controls: the items of ``base`` with their camera images replaced.

    * ``zero`` — every image is 0 in the normalized input, i.e. the ImageNet mean colour (a uniform
      grey) after the loaders' ``(x − mean) / std``;
    * ``shuffle`` — item ``i`` gets the images of item ``source[i]``, a seeded derangement over the
      whole dataset (no item keeps its own images; works with any batch size). Intrinsics,
      extrinsics, map, prior and ground truth stay the item's own; ``image_source_id`` names the
      frame the images came from. Views beyond the other frame's camera count are 0 (grey).
    * ``real`` — unchanged.
    """

    def __init__(self, base: Dataset[Any], mode: str = "real", seed: int = 0) -> None:
        if mode not in IMAGE_MODES:
            raise UsageError(f"--images {mode!r}; choose one of {', '.join(IMAGE_MODES)}")
        self.base, self.mode, self.seed = base, mode, int(seed)
        n = len(base)  # type: ignore[arg-type]
        self.source = derangement(n, self.seed) if mode == "shuffle" else list(range(n))

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = dict(self.base[index])
        if self.mode == "zero":
            item["images"] = torch.zeros_like(item["images"])
        elif self.mode == "shuffle":
            other = self.base[self.source[index]]
            own, theirs = item["images"], other["images"]
            if theirs.shape == own.shape:
                item["images"] = theirs.clone()
            else:
                if theirs.shape[1:] != own.shape[1:]:
                    raise UvilarError(f"cannot shuffle images of shapes {tuple(theirs.shape)} and {tuple(own.shape)}")
                images = torch.zeros_like(own)
                k = min(own.shape[0], theirs.shape[0])
                images[:k] = theirs[:k]
                item["images"] = images
            item["image_source_id"] = str(other["frame_id"])
        return item


def image_control(
    dataset: Dataset[Any], collate_fn: Callable[[list[Any]], Batch], mode: str = "real", seed: int = 0
) -> tuple[Dataset[Any], Callable[[list[Any]], Batch]]:
    """(dataset, collate) with the ``--images`` control applied; ``real`` returns them unchanged.

    The collate keeps ``image_source_id`` (a list of frame ids) next to the batch the base collate makes."""
    if mode == "real":
        return dataset, collate_fn
    wrapped = ImageControlDataset(dataset, mode, seed)

    def collate_with_source(items: list[Any]) -> Batch:
        sources = [it.pop("image_source_id", None) for it in items]
        batch = collate_fn(items)
        if any(s is not None for s in sources):
            batch["image_source_id"] = [str(s) for s in sources]
        return batch

    return wrapped, collate_with_source
