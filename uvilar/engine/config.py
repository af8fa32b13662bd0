"""Run configuration files (YAML) and the training configuration.

A run file records everything needed to reproduce a run::

    model:
      name: uvilar            # a plugin of the `uvilar.models` entry-point group
      config: {dim: 64, ...}  # the plugin's config (unknown keys are errors)
    train: {epochs: 10, batch_size: 4, lr: 3.0e-4, ...}   # TrainConfig
    data: {image_size: [128, 256], map_resolution_m: 0.5}  # DataConfig (how sets are read)

A ``base: ../uvilar.yaml`` key merges this file over another. ``uvilar train`` writes the resolved file (data-derived fields filled in) to ``RUN/config.yaml``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from uvilar.errors import UvilarError


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 10
    batch_size: int = 4
    optimizer: str = "adamw"  # adamw | adam | sgd
    lr: float = 3e-4
    weight_decay: float = 1e-2
    lr_schedule: str = "cosine"  # cosine | step | constant (after linear warmup)
    warmup_steps: int = 50
    step_gamma: float = 0.1  # `step`: multiply the LR by this at each of step_epochs
    step_epochs: tuple[int, ...] = ()
    grad_clip_norm: float = 5.0  # 0 disables clipping
    amp: bool = True  # mixed precision; only on CUDA
    num_workers: int = 0
    seed: int = 0
    max_steps: int | None = None  # stop after this many optimizer steps in total
    checkpoint_every_steps: int = 200
    val_max_batches: int | None = None  # cap validation (None = the whole split)
    train_split: str = "train"
    val_split: str = "val"

    def __post_init__(self) -> None:
        choices = {"optimizer": ("adamw", "adam", "sgd"), "lr_schedule": ("cosine", "step", "constant")}
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise UvilarError(f"train.{key} = {getattr(self, key)!r}; choose one of {', '.join(allowed)}")
        if self.batch_size < 1 or self.epochs < 1:
            raise UvilarError(f"train.batch_size and train.epochs must be ≥ 1, got {self.batch_size}, {self.epochs}")

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> TrainConfig:
        d = dict(d or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise UvilarError(f"unknown train key(s) {unknown}; valid keys: {', '.join(sorted(names))}")
        if isinstance(d.get("step_epochs"), list):
            d["step_epochs"] = tuple(d["step_epochs"])
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class DataConfig:
    """How a sample set is read for the model (LocalizationDataset options)."""

    image_size: tuple[int, int] = (128, 256)  # (H, W); backbone cost ∝ H·W·cameras
    map_resolution_m: float | None = 0.5  # crop resolution; None = the store's (0.25 m: 4× the encoder cost)
    max_cameras: int | None = None  # e.g. 1 to use only the first (front) camera
    train_augment: bool = True  # photometric jitter on the training split
    augment_strength: float = 0.3

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> DataConfig:
        d = dict(d or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise UvilarError(f"unknown data key(s) {unknown}; valid keys: {', '.join(sorted(names))}")
        if isinstance(d.get("image_size"), list):
            d["image_size"] = tuple(d["image_size"])
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class RunConfig:
    model_name: str = "uvilar"
    model_config: dict[str, Any] = field(default_factory=dict)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> RunConfig:
        d = dict(d or {})
        unknown = sorted(set(d) - {"model", "train", "data"})
        if unknown:
            raise UvilarError(f"unknown top-level key(s) {unknown} in the run config; valid: model, train, data")
        model = dict(d.get("model") or {})
        bad = sorted(set(model) - {"name", "config"})
        if bad:
            raise UvilarError(f"unknown model key(s) {bad}; valid: name, config")
        return cls(str(model.get("name", "uvilar")), dict(model.get("config") or {}),
                   TrainConfig.from_dict(d.get("train")), DataConfig.from_dict(d.get("data")))

    def to_dict(self) -> dict[str, Any]:
        return {"model": {"name": self.model_name, "config": dict(self.model_config)}, "train": self.train.to_dict(),
                "data": self.data.to_dict()}


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``; nested mappings merge, everything else replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_run_dict(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The YAML mapping of a run file, with its ``base:`` file (relative path) merged underneath."""
    if not path.is_file():
        raise UvilarError(f"config file {path} not found; see configs/ for examples")
    if path.resolve() in seen:
        raise UvilarError(f"config {path} includes itself through `base:`")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise UvilarError(f"{path} is not valid YAML: {e}") from e
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise UvilarError(f"{path} must hold a mapping with `model:`, `train:` and `data:`")
    base = data.pop("base", None)
    if base is None:
        return data
    return deep_merge(read_run_dict(path.parent / str(base), (*seen, path.resolve())), data)


def load_run_config(path: str | Path | None) -> RunConfig:
    """Read a run YAML (None → all defaults). A ``base: other.yaml`` key (relative to the
    file) is read first and this file's keys override it (ablation configs use this)."""
    if path is None:
        return RunConfig()
    return RunConfig.from_dict(read_run_dict(Path(path)))
