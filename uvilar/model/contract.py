"""The model plugin contract: what train / infer / evaluate know about a model.

A plugin is a :class:`LocalizationModel` subclass with a :class:`ModelConfig` subclass:

* ``Model.config_class`` — a frozen dataclass with defaults; ``from_dict`` rejects unknown keys.
* ``forward(batch) -> dict[str, Tensor]`` over a batch of :mod:`uvilar.batch`.
* ``loss(batch, output) -> dict[str, Tensor]`` with a scalar ``"total"`` (other entries are logged).
* ``predict(output) -> Prediction``: ``pose_in_crop`` [B, 3] (x fwd m, y left m, yaw rad, in the
  prior's crop frame like ``gt_pose_in_crop``), ``sigma`` [B, 3] (m, m, rad: one standard
  deviation per DoF), ``uncertainty`` [B, 3] (the model's own per-DoF uncertainty score; for
  U-ViLAR the entropies of eq. 10, nats) and ``extras`` (probability volumes, fields, for viz).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

from torch import Tensor, nn

from uvilar.batch import Batch
from uvilar.errors import UvilarError

C = TypeVar("C", bound="ModelConfig")


@dataclass(frozen=True)
class ModelConfig:
    """Base of plugin configurations: frozen, with defaults, strict about keys."""

    # map channels of the tile store; filled from the data at construction (None = unknown yet)
    in_channels: int | None = None

    @classmethod
    def from_dict(cls: type[C], d: dict[str, Any] | None) -> C:
        """Build from a plain dict; unknown keys raise a UvilarError listing the valid ones."""
        d = dict(d or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise UvilarError(
                f"unknown {cls.__name__} key(s) {unknown}; valid keys: {', '.join(sorted(names))}"
            )
        hints = typing.get_type_hints(cls)
        for k, v in list(d.items()):
            if isinstance(v, list) and "tuple" in str(hints.get(k, "")):
                d[k] = tuple(v)
        try:
            return cls(**d)
        except (TypeError, ValueError) as e:
            raise UvilarError(f"bad {cls.__name__}: {e}") from e

    def to_dict(self) -> dict[str, Any]:
        """Plain (YAML/JSON/weights_only-safe) dict; tuples become lists."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    def replace(self: C, **changes: Any) -> C:
        return dataclasses.replace(self, **changes)


@dataclass
class Prediction:
    """Per-frame output of :meth:`LocalizationModel.predict` (see the module docstring)."""

    pose_in_crop: Tensor
    sigma: Tensor
    uncertainty: Tensor
    extras: dict[str, Tensor] = field(default_factory=dict)


class LocalizationModel(nn.Module):
    """Base class of model plugins. Subclasses set ``config_class`` and implement the contract."""

    config_class: ClassVar[type[ModelConfig]] = ModelConfig

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config

    def forward(self, batch: Batch) -> dict[str, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def loss(self, batch: Batch, output: dict[str, Tensor]) -> dict[str, Tensor]:  # pragma: no cover
        raise NotImplementedError

    def predict(self, output: dict[str, Tensor]) -> Prediction:  # pragma: no cover - abstract
        raise NotImplementedError
