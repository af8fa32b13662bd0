"""Small layers shared by the model's parts."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class PositiveScale(nn.Module):
    """A learnable positive scalar ``s = exp(rate · p)`` (a temperature or a prior strength).

    Adam moves every parameter by about ``lr`` per step whatever its size, so a plain scalar
    initialized at 10 can only reach ≈ 10.4 in 400 steps at lr 1e-3: the softmax temperatures
    stayed frozen at their initial values and the pose histograms and posteriors stayed flat.
    In log space with ``rate`` 10, each step moves ``log s`` by up to ``rate · lr``, so ``s`` can
    change by an order of magnitude in a few hundred steps, and it stays positive.
    """

    def __init__(self, init: float, rate: float = 10.0) -> None:
        super().__init__()
        if init <= 0:
            raise ValueError(f"PositiveScale needs init > 0, got {init}")
        self.rate = rate
        self.log = nn.Parameter(torch.tensor(math.log(init) / rate))

    def forward(self) -> Tensor:
        return torch.exp(self.rate * self.log)

    def fill_(self, value: float) -> None:
        """Set the value (tests, analysis)."""
        with torch.no_grad():
            self.log.fill_(math.log(value) / self.rate)
