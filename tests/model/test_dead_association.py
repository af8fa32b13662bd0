"""A dead global association (every similarity under eq. 5's ReLU, P exactly uniform) is announced once:
the paper-literal variant reached that state in its first 20 steps, silently, with its losses still moving."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import pytest
import torch

from uvilar.batch import Batch
from uvilar.model.uvilar_model import UViLAR

LOGGER = "uvilar.model.uvilar_model"


def test_a_dead_association_is_warned_about_once_and_a_live_one_never(
    batch1: Batch, tiny: Callable[..., UViLAR], caplog: pytest.LogCaptureFixture
) -> None:
    model = tiny().train()
    assert model.ga.mix is not None and model.ga.mix.bias is not None
    caplog.set_level(logging.WARNING, logger=LOGGER)
    model.loss(batch1, model(batch1))
    assert not [r for r in caplog.records if "association is exactly uniform" in r.getMessage()]

    with torch.no_grad():
        model.ga.mix.bias.fill_(-1e6)  # every pre-activation of eq. 5 below 0: S_uncert = 0
    for _ in range(2):
        out = model(batch1)
        losses = model.loss(batch1, out)
    valid = out["map_valid_assoc"].flatten(1)[0]
    row = out["log_assoc"][0, 0][valid]
    assert torch.allclose(row, torch.full_like(row, -math.log(int(valid.sum()))))  # what "dead" is
    assert math.isfinite(losses["total"].item())  # training still runs: a warning, not an error
    warned = [r for r in caplog.records if "association is exactly uniform" in r.getMessage()]
    assert len(warned) == 1 and "ga_scaled_dot: true" in warned[0].getMessage()
