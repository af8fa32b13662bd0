"""The exported U-ViLAR matches only the visual BEV cells the cameras of its export frames see: it
still equals PyTorch on frames of that rig, and a frame whose cameras see other cells is refused."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from uvilar.datasets.loader import collate
from uvilar.deploy.export import export_checkpoint
from uvilar.deploy.runtime import OnnxModel
from uvilar.engine.checkpoint import model_from_checkpoint
from uvilar.errors import UvilarError
from uvilar.model.uvilar_model import UViLAR
from uvilar.sim.synthetic import SyntheticConfig, SyntheticLocalizationDataset


def frames(n: int, seed: int) -> dict[str, torch.Tensor]:
    ds = SyntheticLocalizationDataset(
        SyntheticConfig(num_samples=n, seed=seed, num_cameras=1, image_hw=(32, 64), map_resolution_m=0.5)
    )
    return collate([ds[i] for i in range(n)])


def turned(batch: dict[str, torch.Tensor], yaw_deg: float) -> dict[str, torch.Tensor]:
    """The same frames with the camera turned about the vehicle's z axis (it looks to the left)."""
    a = math.radians(yaw_deg)
    rz = torch.eye(4)
    rz[:2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return {**batch, "cam_to_vehicle": rz @ batch["cam_to_vehicle"]}


def test_the_graph_matches_the_cells_its_cameras_see_and_records_them(
    checkpoints: dict[str, Path], exported: dict[str, Path]
) -> None:
    model, _ = model_from_checkpoint(checkpoints["uvilar"])
    assert isinstance(model, UViLAR)
    onnx_model = OnnxModel(exported["uvilar"])
    cells = onnx_model.meta["bev_cells"]
    seen = model.camera_cells(frames(2, 11))
    assert cells["mode"] == "cameras" and cells["of"] == seen[0].numel()
    # the front camera sees part of the BEV: the graph keeps those cells (and a margin), not all
    assert int(seen.any(0).sum()) <= cells["kept"] < cells["of"]
    # the baseline correlates every cell: its graph keeps them all and says so
    assert OnnxModel(exported["template-matching"]).meta["bev_cells"] == {"mode": "all"}


def test_a_frame_whose_cameras_see_other_cells_is_refused_and_an_all_cells_export_runs_it(
    checkpoints: dict[str, Path], exported: dict[str, Path], tmp_path: Path
) -> None:
    batch = turned(frames(2, 11), 90.0)
    with pytest.raises(UvilarError, match=r"BEV cell\(s\) that .* leaves out.*--bev-cells all"):
        OnnxModel(exported["uvilar"]).run(batch)
    path, report = export_checkpoint(checkpoints["uvilar"], tmp_path / "all.onnx", data="synthetic:2", bev_cells="all")
    assert report["metadata"]["bev_cells"] == {"mode": "all"}
    model, _ = model_from_checkpoint(checkpoints["uvilar"])
    with torch.no_grad():
        ref = model.predict(model(batch))
    got = OnnxModel(path).run(batch)
    assert np.abs(got["pose_in_crop"][:, :2] - ref.pose_in_crop[:, :2].numpy()).max() < 1e-3
    assert np.degrees(np.abs(got["pose_in_crop"][:, 2] - ref.pose_in_crop[:, 2].numpy())).max() < 1e-3
    assert np.all(np.abs(got["sigma"] - ref.sigma.numpy()) <= 1e-3 * np.abs(ref.sigma.numpy()) + 1e-9)


def test_an_unknown_cell_choice_is_refused(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(UvilarError, match="choose one of cameras, all"):
        export_checkpoint(checkpoints["uvilar"], tmp_path / "x.onnx", data="synthetic:2", bev_cells="some")
