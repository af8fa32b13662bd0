"""Run configuration files (YAML) and the training configuration.

A run file records everything needed to reproduce a run::

    model:
      name: uvilar            # a plugin of the `uvilar.models` entry-point group
      config: {dim: 64, ...}  # the plugin's config (unknown keys are errors)
    train: {epochs: 10, batch_size: 4, lr: 3.0e-4, ...}   # TrainConfig
    data: {image_size: [128, 256], map_resolution_m: 0.5, fresh_priors: true}  # DataConfig (how sets are read)

A ``base: ../uvilar.yaml`` key merges this file over another. ``uvilar train`` writes the resolved file
(data-derived fields filled in) to ``RUN/config.yaml``.

Command-line overrides (``--set KEY.PATH=VALUE``, :func:`apply_overrides`) address the same keys
by dotted path (``model.config.dim``, ``train.lr``, ``data.image_size``); a value is YAML
(``[128, 256]``, ``null``, ``true``) typed by the config dataclass's field.
"""

from __future__ import annotations

import math
import os
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from uvilar.config import (
    ConfigError,
    TypeMismatch,
    coerce,
    config_to_dict,
    field_types,
    load_yaml,
    parse_config,
    type_name,
)
from uvilar.errors import UsageError, UvilarError
from uvilar.io import brief, read_input_text

S = TypeVar("S")


def default_num_workers(cap: int = 8) -> int:
    """The CPUs this process may use (its affinity mask where the OS has one), shared with the
    other ranks on this machine under torchrun (``LOCAL_WORLD_SIZE``), at most ``cap``."""
    from uvilar.system import usable_cpus

    n = usable_cpus()
    try:
        local_ranks = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        local_ranks = 1
    return max(1, min(cap, n // local_ranks))


LOGGERS = ("jsonl", "tensorboard")


# the `uvilar train` options that set a train key (named in its errors)
_FLAGS = {"train.epochs": "--epochs", "train.max_steps": "--max-steps", "train.batch_size": "--batch-size"}


def _where(section: str, key: str) -> str:
    flag = _FLAGS.get(f"{section}.{key}")
    return f"{section}.{key}" + (f" ({flag})" if flag else "")


def _check_count(cfg: Any, section: str, key: str, minimum: int, optional: bool = False) -> None:
    """A whole-number field ``≥ minimum`` (or None when ``optional``)."""
    v = getattr(cfg, key)
    if optional and v is None:
        return
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        unset = ", or null for none" if optional else ""
        raise UvilarError(
            f"{_where(section, key)} must be ≥ {minimum} (a whole number{unset}), got {brief(v)}; fix it in "
            f"the run config or with --set {section}.{key}=N"
        )


def _check_number(cfg: Any, section: str, key: str, positive: bool, optional: bool = False) -> None:
    """A finite number field, > 0 (``positive``) or ≥ 0 (or None when ``optional``)."""
    v = getattr(cfg, key)
    if optional and v is None:
        return
    bound = "> 0" if positive else "≥ 0"
    ok = (
        not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 if positive else v >= 0)
    )
    if not ok:
        unset = " (or null)" if optional else ""
        raise UvilarError(
            f"{_where(section, key)} must be a finite number {bound}{unset}, got {brief(v)}; fix it in the "
            f"run config or with --set {section}.{key}=VALUE"
        )


def _parse_section(cls: type[S], section: str, d: Mapping[str, Any] | None) -> S:
    """``d`` as the ``section`` config ``cls`` (:func:`uvilar.config.parse_config`); a value of the
    wrong type names the key, its ``uvilar train`` flag and the ``--set`` that fixes it."""
    try:
        return parse_config(cls, d, section)
    except ConfigError as e:
        if e.key is None:
            raise
        raise UvilarError(
            f"{_where(section, e.key)} = {brief(e.value)}: it takes {e.expected}; fix it in the "
            f"run config or with --set {section}.{e.key}=VALUE"
        ) from None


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
    # loader processes: the CPUs this process may use (affinity; divided among torchrun's local ranks),
    # at most 8; 0 loads in the training process
    num_workers: int = field(default_factory=default_num_workers)
    seed: int = 0
    max_steps: int | None = None  # stop after this many optimizer steps in total
    checkpoint_every_steps: int = 200  # last.pt (and step_NNNNNN.pt with keep_last_k) every N steps
    keep_last_k: int = 0  # keep the K latest periodic step_NNNNNN.pt besides last.pt / best.pt; 0: none
    val_every_steps: int = 0  # also validate every N optimizer steps (0: only at the end of each epoch)
    val_per_epoch: bool = True  # validate after each epoch; false with val_every_steps > 0: every N steps only
    val_max_batches: int | None = None  # cap validation (None = the whole split)
    train_split: str = "train"
    val_split: str = "val"
    logger: str = (
        "jsonl"  # jsonl: RUN/log.jsonl; tensorboard: also RUN/tensorboard/ (pip install 'uvilar[tensorboard]')
    )

    def __post_init__(self) -> None:
        choices = {
            "optimizer": ("adamw", "adam", "sgd"),
            "lr_schedule": ("cosine", "step", "constant"),
            "logger": LOGGERS,
        }
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise UvilarError(f"train.{key} = {brief(getattr(self, key))}; choose one of {', '.join(allowed)}")
        for key in ("epochs", "batch_size", "checkpoint_every_steps"):
            _check_count(self, "train", key, minimum=1)
        for key in ("num_workers", "keep_last_k", "val_every_steps", "warmup_steps"):
            _check_count(self, "train", key, minimum=0)
        for key in ("max_steps", "val_max_batches"):
            _check_count(self, "train", key, minimum=1, optional=True)
        _check_number(self, "train", "lr", positive=False)  # 0: frozen weights (a BatchNorm-only pass)
        _check_number(self, "train", "step_gamma", positive=True)
        for key in ("weight_decay", "grad_clip_norm"):
            _check_number(self, "train", key, positive=False)
        if any(isinstance(e, bool) or not isinstance(e, int) or e < 0 for e in self.step_epochs):
            raise UvilarError(
                f"train.step_epochs = {list(self.step_epochs)}; give whole epoch numbers ≥ 0, e.g. [8, 11]"
            )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> TrainConfig:
        return _parse_section(cls, "train", d)

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)


@dataclass(frozen=True)
class DataConfig:
    """How a sample set is read for the model (LocalizationDataset options)."""

    image_size: tuple[int, int] = (128, 256)  # (H, W); backbone cost ∝ H·W·cameras
    map_resolution_m: float | None = 0.5  # crop resolution; None = the store's (0.25 m: 4× the encoder cost)
    max_cameras: int | None = None  # e.g. 1 to use only the first (front) camera
    train_augment: bool = True  # photometric jitter on the training split
    augment_strength: float = 0.3
    # training items draw a fresh prior each epoch from the set's noise model, seeded by (train.seed,
    # epoch, item index); false: the stored priors (validation and test always keep them)
    fresh_priors: bool = True

    def __post_init__(self) -> None:
        size = self.image_size
        if len(size) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in size):
            raise UvilarError(
                f"data.image_size = {list(size)}; give [HEIGHT, WIDTH] in pixels, whole numbers ≥ 1, e.g. [128, 256]"
            )
        _check_number(self, "data", "map_resolution_m", positive=True, optional=True)
        _check_count(self, "data", "max_cameras", minimum=1, optional=True)
        _check_number(self, "data", "augment_strength", positive=False)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> DataConfig:
        return _parse_section(cls, "data", d)

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)


@dataclass(frozen=True)
class _RunSections:
    """The top level of a run file (each section None or a mapping; ``base:`` is merged before)."""

    model: dict[str, Any] | None = None
    train: dict[str, Any] | None = None
    data: dict[str, Any] | None = None


@dataclass(frozen=True)
class _ModelSection:
    """The ``model:`` section of a run file."""

    name: str = "uvilar"
    config: dict[str, Any] | None = None


@dataclass(frozen=True)
class RunConfig:
    model_name: str = "uvilar"
    model_config: dict[str, Any] = field(default_factory=dict)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> RunConfig:
        """A run file's mapping (``model: {name, config}``, ``train:``, ``data:``), strictly: an
        unknown key at any level is refused with the valid ones. The plugin's config stays a dict
        here (the plugin parses it when the model is built)."""
        sections = parse_config(_RunSections, d, "run config")
        model = parse_config(_ModelSection, sections.model, "model")
        return cls(
            model.name,
            dict(model.config or {}),
            TrainConfig.from_dict(sections.train),
            DataConfig.from_dict(sections.data),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": {"name": self.model_name, "config": dict(self.model_config)},
            "train": self.train.to_dict(),
            "data": self.data.to_dict(),
        }


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``; nested mappings merge, everything else replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_run_dict(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The YAML mapping of a run file, with its ``base:`` file (relative path) merged underneath."""
    if not path.exists():
        raise UvilarError(f"config file {path} not found; see configs/ for examples")
    if path.resolve() in seen:
        raise UvilarError(f"config {path} includes itself through `base:`")
    # a regular file of at most MAX_BYTES["yaml"], aliases and nesting bounded
    data = load_yaml(read_input_text(path, "yaml", "config file"), str(path), "fix the run file (see configs/)")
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


# --- command-line overrides: --set KEY.PATH=VALUE -------------------------------------------


def _is_str_field(hint: Any) -> bool:
    return hint is str or (typing.get_origin(hint) in (typing.Union, types.UnionType) and str in typing.get_args(hint))


def parse_value(key: str, text: str, hint: Any) -> Any:
    """The text of ``--set KEY=TEXT`` as the field type ``hint``: YAML syntax (``[1, 2]``, ``null``,
    ``true``, ``1.0e-4``); a str field takes the text as it is unless it is quoted or null."""
    try:
        value = load_yaml(text, f"--set {key}") if text.strip() else None
    except UvilarError:
        value = text
    if _is_str_field(hint) and value is not None and not isinstance(value, str):
        value = text  # e.g. a split named 2019
    try:
        out = coerce(value, hint, key)
    except TypeMismatch:
        raise UsageError(
            f"--set {key}={brief(text)}: {key} takes {type_name(hint)}; write a YAML value of that type, "
            "e.g. 3, 1.0e-4, true, null, [128, 256]"
        ) from None
    return list(out) if isinstance(out, tuple) else out


def split_assignment(item: str) -> tuple[str, str]:
    """``"train.lr=1e-4"`` → ``("train.lr", "1e-4")``."""
    key, sep, text = item.partition("=")
    if not sep or not key.strip():
        raise UsageError(f"--set {brief(item)}; write KEY.PATH=VALUE, e.g. train.lr=1.0e-4 or model.config.dim=64")
    return key.strip(), text


def _model_hints(model_name: str) -> dict[str, Any]:
    from uvilar.model.registry import get_model_class

    try:
        return field_types(get_model_class(model_name).config_class)
    except ValueError as e:  # an unknown plugin name
        raise UvilarError(str(e)) from e


def _assign(target: dict[str, Any], section: str, name: str, key: str, text: str, hints: Mapping[str, Any]) -> None:
    if name not in hints:
        raise UsageError(f"--set {key}: unknown {section} key {brief(name)}; valid: {', '.join(sorted(hints))}")
    target[name] = parse_value(key, text, hints[name])


def apply_overrides(run: RunConfig, items: Sequence[str]) -> RunConfig:
    """``run`` with ``--set`` assignments: ``model.name``, ``model.config.KEY``, ``train.KEY``,
    ``data.KEY`` (typed by the config dataclasses; unknown keys are refused with the valid ones)."""
    if not items:
        return run
    d = run.to_dict()
    pairs = [split_assignment(item) for item in items]
    for key, text in pairs:
        if key == "model.name":
            d["model"]["name"] = text.strip()
    hints = {
        "model.config": _model_hints(d["model"]["name"]),
        "train": field_types(TrainConfig),
        "data": field_types(DataConfig),
    }
    targets = {"model.config": d["model"]["config"], "train": d["train"], "data": d["data"]}
    for key, text in pairs:
        if key == "model.name":
            continue
        section, _, name = key.rpartition(".")
        if section not in targets or not name:
            raise UsageError(
                f"--set {key}: a key is model.name, model.config.KEY, train.KEY or data.KEY (e.g. train.lr=1.0e-4)"
            )
        _assign(targets[section], section, name, key, text, hints[section])
    from uvilar.model.registry import get_model_class

    get_model_class(d["model"]["name"]).config_class.from_dict(d["model"]["config"])  # refuse bad values now
    return RunConfig.from_dict(d)


def model_config_overrides(model_name: str, config: Mapping[str, Any], items: Sequence[str]) -> dict[str, Any]:
    """``config`` (a plugin config dict) with ``--set model.config.KEY=VALUE`` assignments (infer,
    evaluate, track: the checkpoint's training and data settings stay as they were)."""
    out = dict(config)
    hints = _model_hints(model_name)
    for item in items:
        key, text = split_assignment(item)
        section, _, name = key.rpartition(".")
        if section != "model.config" or not name:
            raise UsageError(
                f"--set {key}: here only model.config.KEY can be set (the training and data settings "
                "are the checkpoint's), e.g. model.config.cand_yaw=5"
            )
        _assign(out, section, name, key, text, hints)
    return out


# --- comparing configs (a resumed run must not silently change its config) ------------------


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings → ``{"train.lr": 1e-4, ...}`` (tuples as lists)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        path = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, path + "."))
        else:
            out[path] = list(v) if isinstance(v, tuple) else v
    return out


def config_changes(old: Mapping[str, Any], new: Mapping[str, Any], ignore: Sequence[str] = ()) -> list[str]:
    """``["train.lr: 0.001 → 0.0003", ...]``: the dotted keys where two nested configs differ."""
    a, b = flatten(old), flatten(new)
    unset = object()

    def show(v: Any) -> str:
        return "(unset)" if v is unset else repr(v)

    lines = []
    for key in sorted(a.keys() | b.keys()):
        va, vb = a.get(key, unset), b.get(key, unset)
        if key not in ignore and va != vb:
            lines.append(f"{key}: {show(va)} → {show(vb)}")
    return lines
