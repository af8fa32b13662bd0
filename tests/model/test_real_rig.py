"""The view transform with the real nuScenes rig: six real images, real intrinsics and extrinsics."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from uvilar.batch import IMAGENET_MEAN, IMAGENET_STD, Batch
from uvilar.datasets.loader import load_image, resize_intrinsics
from uvilar.model.uvilar_model import UViLAR

NUSCENES = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "nuscenes"


@pytest.fixture(scope="module")
def real_batch() -> Batch:
    demo = json.loads((NUSCENES / "demo_sample.json").read_text())
    h, w = 48, 80
    images, ks, extr = [], [], []
    for cam in demo["cameras"].values():
        img = load_image(NUSCENES / cam["file"], (h, w), (cam["width"], cam["height"])).astype(np.float32) / 255
        images.append(((img - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1))
        ks.append(resize_intrinsics(np.array(cam["intrinsics"]), w / cam["width"], h / cam["height"]))
        extr.append(np.array(cam["cam2ego"]))
    s = 64
    return {
        "images": torch.tensor(np.stack(images), dtype=torch.float32)[None],
        "intrinsics": torch.tensor(np.stack(ks), dtype=torch.float32)[None],
        "cam_to_vehicle": torch.tensor(np.stack(extr), dtype=torch.float32)[None],
        "camera_valid": torch.ones(1, 6, dtype=torch.bool),
        "map": torch.rand(1, 4, s, s),
        "map_valid": torch.ones(1, s, s, dtype=torch.bool),
        "map_resolution_m": torch.tensor([0.5]),
        "gt_pose_in_crop": torch.zeros(1, 3),
        "prior_pose": torch.zeros(1, 3, dtype=torch.float64),
        "gt_pose": torch.zeros(1, 3, dtype=torch.float64),
        "search_radius_m": torch.tensor([2.0]),
        "search_yaw_rad": torch.tensor([0.035]),
        "frame_id": ["demo"],
    }


def test_six_real_cameras_see_all_around_and_the_front_one_only_ahead(
    real_batch: Batch, tiny: Callable[..., UViLAR]
) -> None:
    model = tiny(bev_x_range_m=(-6.0, 6.0)).eval()
    with torch.no_grad():
        out = model(real_batch)
        vis_all = out["visible"][0]
        front = dict(real_batch)
        front["camera_valid"] = torch.tensor([[True, False, False, False, False, False]])  # CAM_FRONT
        vis_front = model(front)["visible"][0]
    # the rig covers the surround (blind gaps between neighbouring views remain close to the car)
    assert float(vis_all.float().mean()) > 0.75
    assert float(vis_front.float().mean()) < 0.5
    assert not vis_front[6:].any()  # rows 6.. are behind the vehicle (x < 0)
    assert vis_front[:6].any()
    assert torch.isfinite(model.predict(out).pose_in_crop).all()
