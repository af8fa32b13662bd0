"""SE(2) warps: exact recovery of known shifts and rotations; agreement with the grid conventions."""

from __future__ import annotations

import math

import numpy as np
import torch

from uvilar.geometry import compose
from uvilar.maps.grid import crop_pixel_to_vehicle, vehicle_to_crop_pixel
from uvilar.model.warp import (
    grid_cell_centers,
    pose_to_crop_pixel,
    sample_crop,
    se2_apply,
    warp_to_grid,
)


def test_cell_centres_follow_the_crop_convention() -> None:
    centres = grid_cell_centers(6, 6, 3.0, 3.0, 1.0).numpy()
    i, j = np.meshgrid(np.arange(6) + 0.5, np.arange(6) + 0.5, indexing="ij")
    x, y = crop_pixel_to_vehicle(i, j, 6, 1.0)
    np.testing.assert_allclose(centres[..., 0], x)
    np.testing.assert_allclose(centres[..., 1], y)
    pix = pose_to_crop_pixel(torch.tensor([[1.25, -2.0]]), 6, torch.tensor([0.5])).numpy()[0]
    np.testing.assert_allclose(pix, vehicle_to_crop_pixel(1.25, -2.0, 6, 0.5))


def test_se2_apply_matches_pose_composition() -> None:
    pose = np.array([1.0, -2.0, 0.7])
    pts = np.array([[3.0, 1.0], [-1.0, 0.5]])
    out = se2_apply(torch.tensor(pose).view(1, 3), torch.tensor(pts)).numpy()
    expect = compose(pose, np.c_[pts, np.zeros(2)])[:, :2]
    np.testing.assert_allclose(out, expect, atol=1e-12)


def test_sampling_at_cell_centres_is_exact() -> None:
    feats = torch.randn(1, 3, 8, 8)
    pts = grid_cell_centers(8, 8, 2.0, 2.0, 0.5).unsqueeze(0)
    out = sample_crop(feats, pts, 0.5)
    torch.testing.assert_close(out, feats, rtol=0, atol=1e-6)


def test_warp_recovers_a_known_shift_exactly() -> None:
    feats = torch.randn(1, 2, 10, 10)
    dst = grid_cell_centers(10, 10, 5.0, 5.0, 1.0).unsqueeze(0)
    # the source frame sits 2 m ahead and 3 m to the right of the destination frame
    out = warp_to_grid(feats, 5.0, 5.0, 1.0, dst, torch.tensor([[[[2.0, -3.0, 0.0]]]]))
    # destination point q ↔ source point q − (2, −3): 2 rows further down, 3 columns further left
    expect = torch.zeros_like(feats)
    expect[..., 0:8, 3:10] = feats[..., 2:10, 0:7]
    torch.testing.assert_close(out, expect, rtol=0, atol=1e-6)


def test_warp_recovers_a_known_rotation_exactly() -> None:
    feats = torch.randn(1, 2, 8, 8)
    dst = grid_cell_centers(8, 8, 4.0, 4.0, 1.0).unsqueeze(0)
    out = warp_to_grid(feats, 4.0, 4.0, 1.0, dst, torch.tensor([[[[0.0, 0.0, math.pi / 2]]]]))
    # source +x (row 0) now points along destination +y (column 0): a 90° turn of the image
    torch.testing.assert_close(out, torch.rot90(feats, 1, dims=(-2, -1)), rtol=0, atol=1e-5)


def test_warp_is_differentiable_in_the_pose() -> None:
    feats = torch.randn(1, 1, 8, 8)
    pose = torch.tensor([[[[0.3, -0.2, 0.1]]]], requires_grad=True)
    dst = grid_cell_centers(8, 8, 4.0, 4.0, 1.0).unsqueeze(0)
    warp_to_grid(feats, 4.0, 4.0, 1.0, dst, pose).sum().backward()
    assert pose.grad is not None and torch.all(pose.grad.abs() > 0)
