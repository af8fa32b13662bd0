"""A minimal outside plugin: predicts one learned correction for every frame (the mean offset)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from uvilar.model.contract import LocalizationModel, ModelConfig, Prediction


@dataclass(frozen=True)
class TinyOffsetConfig(ModelConfig):
    init_sigma: float = 1.0


class TinyOffset(LocalizationModel):
    config_class = TinyOffsetConfig

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.offset = nn.Parameter(torch.zeros(3))

    def forward(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        b = batch["map"].shape[0]
        return {"pose": self.offset.expand(b, 3)}

    def loss(self, batch: dict[str, Any], output: dict[str, Tensor]) -> dict[str, Tensor]:
        total = (output["pose"] - batch["gt_pose_in_crop"]).abs().sum(-1).mean()
        return {"total": total}

    def predict(self, output: dict[str, Tensor]) -> Prediction:
        pose = output["pose"]
        sigma = torch.full_like(pose, float(getattr(self.config, "init_sigma", 1.0)))
        return Prediction(pose_in_crop=pose, sigma=sigma, uncertainty=sigma)
