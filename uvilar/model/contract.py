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
* ``export_inputs`` — the batch keys its exported graph (:mod:`uvilar.deploy`) takes, of
  :data:`EXPORT_INPUTS`; the graph returns :data:`EXPORT_OUTPUTS` (``predict``'s three tensors):
  :meth:`LocalizationModel.export_forward` is ``predict(forward(batch))`` over them, in eval mode,
  so losses and training-only parts are never traced. Code that raises on bad data values checks
  :func:`exporting` first (an exported graph cannot raise; the runtime checks its metadata).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import torch
from torch import Tensor, nn

from uvilar.batch import Batch
from uvilar.config import config_to_dict, parse_config

C = TypeVar("C", bound="ModelConfig")

# the batch tensors an exported graph may take (uvilar.batch; batch dimension first, dynamic) and its outputs
EXPORT_INPUTS = (
    "images",
    "intrinsics",
    "cam_to_vehicle",
    "camera_valid",
    "map",
    "map_valid",
    "map_resolution_m",
    "search_radius_m",
    "search_yaw_rad",
)
EXPORT_OUTPUTS = ("pose_in_crop", "sigma", "uncertainty")
# the exported graph's check output: [B] int64, the BEV cells the frame's cameras see that the graph
# leaves out (:attr:`~uvilar.model.frontend.BEVModel.export_cells`); 0: the outputs are PyTorch's
EXPORT_CHECK = "unseen_cells"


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


def exporting() -> bool:
    """True while the model is being traced or exported (:mod:`uvilar.deploy`): data-dependent checks
    that raise on bad input (a Python ``if`` on tensor values) are skipped then, as the exported graph
    cannot raise; the runtime checks the data against the model's metadata instead."""
    return bool(torch._C._get_tracing_state() is not None or torch.compiler.is_exporting())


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
    # the inputs of the exported graph (a subset of EXPORT_INPUTS, in this order)
    export_inputs: ClassVar[tuple[str, ...]] = EXPORT_INPUTS

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config

    def forward(self, batch: Batch) -> dict[str, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def loss(self, batch: Batch, output: dict[str, Tensor]) -> dict[str, Tensor]:  # pragma: no cover
        raise NotImplementedError

    def predict(self, output: dict[str, Tensor]) -> Prediction:  # pragma: no cover - abstract
        raise NotImplementedError

    def export_forward(self, *inputs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The exported graph: ``inputs`` in the order of ``export_inputs`` → (pose_in_crop, sigma,
        uncertainty), i.e. ``predict(forward(batch))``; call it in eval mode."""
        pose, sigma, unc, _ = self.export_forward_checked(*inputs)
        return pose, sigma, unc

    def export_forward_checked(self, *inputs: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:meth:`export_forward` and :data:`EXPORT_CHECK` [B] int64 (the forward output's, zeros
        for a model without one)."""
        batch: Batch = dict(zip(self.export_inputs, inputs, strict=True))
        output = self.forward(batch)
        pred = self.predict(output)
        unseen = output.get(EXPORT_CHECK)
        if unseen is None:
            unseen = torch.zeros_like(pred.pose_in_crop[:, 0], dtype=torch.int64)
        return pred.pose_in_crop, pred.sigma, pred.uncertainty, unseen
