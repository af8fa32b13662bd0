"""Tiny checkpoints of both model plugins (untrained: parity does not need a trained model) and
their ONNX exports, made once per session."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from uvilar.engine.checkpoint import save_checkpoint
from uvilar.model.baseline import TemplateMatching, TemplateMatchingConfig
from uvilar.model.contract import LocalizationModel
from uvilar.model.uvilar_model import UViLAR, UViLARConfig
from uvilar.sim.synthetic import CLASS_NAMES

FRONT = ("backbone_blocks", "backbone_width", "dim", "bev_x_range_m", "bev_y_range_m", "pillar_heights_m", "map_width")


def tiny_models(run: dict[str, Any]) -> dict[str, LocalizationModel]:
    """The shared tiny U-ViLAR of tests/conftest.py and a baseline with the same front end, for the
    4-class synthetic maps at 0.5 m/px."""
    import torch

    torch.manual_seed(0)
    cfg = {**run["model"]["config"], "in_channels": 4, "map_resolution_m": 0.5}
    base = {k: cfg[k] for k in FRONT} | {"in_channels": 4, "map_resolution_m": 0.5, "num_rotations": 5}
    return {
        "uvilar": UViLAR(UViLARConfig.from_dict(cfg)),
        "template-matching": TemplateMatching(TemplateMatchingConfig.from_dict(base)),
    }


@pytest.fixture(scope="session")
def checkpoints(
    tmp_path_factory: pytest.TempPathFactory, tiny_run_config: Callable[..., dict[str, Any]]
) -> dict[str, Path]:
    """model name → a checkpoint of it (untrained weights, the tiny run's data config)."""
    run = tiny_run_config()
    root = tmp_path_factory.mktemp("ckpt")
    out = {}
    for name, model in tiny_models(run).items():
        path = root / f"{name}.pt"
        save_checkpoint(
            path,
            {
                "model_name": name,
                "model_config": model.config.to_dict(),
                "data_config": run["data"],
                "state_dict": model.state_dict(),
                "step": 0,
                "class_names": list(CLASS_NAMES),
            },
        )
        out[name] = path
    return out


@pytest.fixture(scope="session")
def exported(checkpoints: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """model name → its ONNX export, traced on two frames of synthetic data (1 camera, 64 m crops)."""
    from uvilar.deploy.export import export_checkpoint

    root = tmp_path_factory.mktemp("onnx")
    return {
        name: export_checkpoint(ckpt, root / f"{name}.onnx", data="synthetic:2")[0]
        for name, ckpt in checkpoints.items()
    }
