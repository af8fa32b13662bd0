"""Checkpoints that load with ``torch.load(weights_only=True)``: tensors and plain Python only.

Contents: ``format``, ``model_name``, ``model_config`` (plain dict), ``train_config``,
``state_dict``, ``optimizer``, ``scheduler``, ``scaler``, ``epoch``, ``step``,
``batch_in_epoch``, ``torch_rng``, ``best``, ``class_names``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from uvilar.errors import UvilarError
from uvilar.model.contract import LocalizationModel
from uvilar.model.registry import build_model

FORMAT = "uvilar-checkpoint/1"


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write atomically (temp file + rename): an interrupted save never leaves a broken file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, **payload}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise UvilarError(f"checkpoint {path} not found; give a .pt written by `uvilar train`")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise UvilarError(f"{path} is not a uvilar checkpoint ({e}); give a .pt written by `uvilar train`") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise UvilarError(f"{path} is not a {FORMAT} checkpoint; give a .pt written by `uvilar train`")
    return ckpt


def model_from_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[LocalizationModel, dict[str, Any]]:
    """Rebuild the model (plugin + config from the file) with its weights, in eval mode."""
    ckpt = load_checkpoint(path)
    model = build_model(ckpt["model_name"], ckpt["model_config"])
    model.load_state_dict(ckpt["state_dict"])
    return model.to(device).eval(), ckpt
