"""benchmarks/oracle_bev.py: the perfect-BEV search must recover a known pose offset, or its
information-ceiling figures would say nothing about the models."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from .conftest import load_benchmark


@pytest.fixture(scope="module")
def oracle():
    return load_benchmark("oracle_bev")


def test_the_search_recovers_a_known_offset_in_x_y_and_yaw(oracle) -> None:
    rng = np.random.default_rng(0)
    blobs = (rng.random((2, 200, 200)) > 0.97).astype(np.float32)
    raster = F.avg_pool2d(torch.from_numpy(blobs).unsqueeze(0), 5, 1, 2)  # smooth 2-class map, 0.5 m px
    grid = SimpleNamespace(origin_x_m=0.0, origin_y_m=100.0, resolution_m=0.5, width_px=200, height_px=200)
    pts = torch.from_numpy(oracle.bev_points(1.0, (0.0, 32.0), 16.0, 80.0, 5.0))
    gt = torch.tensor([40.0, 55.0, 0.6], dtype=torch.float64)
    template = F.grid_sample(
        raster, oracle.to_pixels(oracle.place(gt.view(1, 3), pts), grid).float().unsqueeze(0), align_corners=False
    )[0, :, 0].T
    prior = gt + torch.tensor([1.2, -0.7, math.radians(1.3)], dtype=torch.float64)
    best, _ = oracle.search(raster, grid, template, pts, prior, 2.2, math.radians(2.2), 23)
    best, _ = oracle.search(raster, grid, template, pts, best, 0.15, math.radians(0.15), 13)
    err = (best - gt).abs()
    assert float(err[:2].max()) < 0.05 and math.degrees(float(err[2])) < 0.05


def test_locate_recovers_a_reloc_sized_offset(oracle) -> None:
    rng = np.random.default_rng(1)
    blobs = (rng.random((2, 400, 400)) > 0.985).astype(np.float32)
    raster = F.avg_pool2d(torch.from_numpy(blobs).unsqueeze(0), 5, 1, 2)  # 200 m of map at 0.5 m px
    grid = SimpleNamespace(origin_x_m=0.0, origin_y_m=200.0, resolution_m=0.5, width_px=400, height_px=400)
    pts = torch.from_numpy(oracle.bev_points(1.0, (0.0, 32.0), 16.0, 80.0, 5.0))
    gt = torch.tensor([90.0, 110.0, -0.4], dtype=torch.float64)
    template = F.grid_sample(
        raster, oracle.to_pixels(oracle.place(gt.view(1, 3), pts), grid).float().unsqueeze(0), align_corners=False
    )[0, :, 0].T
    # 2.9 m / 2.9° coarse steps (a ±30 m / ±30° box): the blobs' basins are narrower than a step
    prior = gt + torch.tensor([-12.3, 17.1, math.radians(-21.0)], dtype=torch.float64)
    err = (oracle.locate(raster, grid, template, pts, prior, 30.0, math.radians(30.0)) - gt).abs()
    assert float(err[:2].max()) < 0.05 and math.degrees(float(err[2])) < 0.05


def test_bev_points_stay_inside_the_field_of_view_and_ground_reach(oracle) -> None:
    pts = oracle.bev_points(1.0, (0.0, 32.0), 16.0, 80.0, 7.0)
    assert pts[:, 0].min() >= 7.0 and pts[:, 0].max() < 32.0
    assert np.abs(np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))).max() <= 40.0


def test_smear_points_cover_one_feature_pixel_and_far_cells_smear_over_more_range(oracle) -> None:
    pts = np.array([[10.0, 0.0], [30.0, 2.0]])
    cam_x, cam_h, fx, fy = 1.0, 1.65, 14.0, 23.0
    sm = oracle.smear_points(pts, cam_x, cam_h, fx, fy)
    r = sm[..., 0] - cam_x
    rows, cols = fy * cam_h / r, fx * sm[..., 1] / r
    r0 = pts[:, 0] - cam_x
    assert np.all(np.abs(rows - (fy * cam_h / r0)[:, None]) <= 0.5 + 1e-9)
    assert np.all(np.abs(cols - (fx * pts[:, 1] / r0)[:, None]) <= 0.5 + 1e-9)
    spread = r.max(1) - r.min(1)
    assert spread[1] > 5 * spread[0]  # one feature row spans far more ground at 30 m than at 10 m
