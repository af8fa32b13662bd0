"""The model plugin contract: what train / infer / evaluate know about a model.

A plugin is a :class:`LocalizationModel` subclass with a :class:`ModelConfig` subclass:

* ``Model.config_class`` — a frozen dataclass with defaults; ``from_dict`` types the values by the
  fields and rejects unknown keys (:mod:`uvilar.config`); value checks go in its ``__post_init__``.
* ``forward(batch) -> dict[str, Tensor]`` over a batch of :mod:`uvilar.batch`.
* ``loss(batch, output) -> dict[str, Tensor]`` with a scalar ``"total"`` (other entries are logged).
* ``predict(output) -> Prediction``: ``pose_in_crop`` [B, 3] (x fwd m, y left m, yaw rad, in the
  prior's crop frame like ``gt_pose_in_crop``), ``sigma`` [B, 3] (m, m, rad: one standard
  deviation per DoF), ``uncertainty`` [B, 3] (the model's own per-DoF uncertainty score; for
  U-ViLAR the entropies of eq. 10, nats) and ``extras`` (probability volumes, fields, for viz).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

from torch import Tensor, nn

from uvilar.batch import Batch
from uvilar.config import config_to_dict, parse_config

C = TypeVar("C", bound="ModelConfig")


@dataclass(frozen=True)
class ModelConfig:
    """Base of plugin configurations: frozen, with defaults, strict about keys."""

    # map channels of the tile store; filled from the data at construction (None = unknown yet)
    in_channels: int | None = None

    @classmethod
    def from_dict(cls: type[C], d: Mapping[str, Any] | None) -> C:
        """Build from a plain dict (:func:`uvilar.config.parse_config`: values typed by the fields,
        unknown keys refused with the valid ones; the subclass's ``__post_init__`` checks the values)."""
        return parse_config(cls, d, cls.__name__)

    def to_dict(self) -> dict[str, Any]:
        """Plain (YAML/JSON/weights_only-safe) dict; tuples become lists."""
        return config_to_dict(self)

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
