"""The template-matching baseline: exhaustive correlation finds a known pose; contract outputs."""

from __future__ import annotations

import torch

from uvilar.batch import Batch
from uvilar.model.baseline import TemplateMatching, TemplateMatchingConfig
from uvilar.model.warp import grid_cell_centers, sample_crop, se2_apply


def tiny_baseline(**changes: object) -> TemplateMatching:
    cfg = {
        "in_channels": 4,
        "map_resolution_m": 0.5,
        "backbone_blocks": (1, 1, 1, 1),
        "backbone_width": 8,
        "dim": 8,
        "bev_x_range_m": (0.0, 8.0),
        "bev_y_range_m": (-4.0, 4.0),
        "map_width": 8,
        "num_rotations": 5,
        "yaw_range_deg": 20.0,
        **changes,
    }
    return TemplateMatching(TemplateMatchingConfig.from_dict(cfg))


def test_exhaustive_matching_finds_the_true_cell_and_rotation() -> None:
    model = tiny_baseline()
    fm = torch.nn.functional.avg_pool2d(torch.randn(1, 8, 34, 34), 3, 1)  # 32×32 map BEV at 1 m
    for k, (x, y) in ((3, (3.5, -2.5)), (0, (-6.5, 4.5))):
        gt = torch.tensor([x, y, float(model.yaws[k])])
        vis = grid_cell_centers(8, 8, 8.0, 4.0, 1.0).unsqueeze(0)
        fv = sample_crop(fm, se2_apply(gt.view(1, 1, 1, 3), vis), 1.0)  # what the camera would see
        scores = model.score_volume(fv, fm)[0]
        kk, i, j = (int(v) for v in torch.unravel_index(scores.argmax(), scores.shape))
        assert (kk, i, j) == (k, int(16 - x - 0.5), int(16 - y - 0.5))


def test_forward_loss_predict(batch1: Batch) -> None:
    model = tiny_baseline(bev_x_range_m=(0.0, 12.0), bev_y_range_m=(-6.0, 6.0))
    out = model(batch1)
    assert out["log_scores"].shape == (2, 5, 32, 32)
    torch.testing.assert_close(out["log_scores"].exp().sum(dim=(1, 2, 3)), torch.ones(2))
    losses = model.loss(batch1, out)
    losses["total"].backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    pred = model.predict(out)
    assert pred.pose_in_crop.shape == pred.sigma.shape == (2, 3)
    assert torch.all(pred.pose_in_crop[:, :2].abs() <= 16.0)


def test_scores_stay_inside_the_prior_search_region(batch1: Batch) -> None:
    model = tiny_baseline(bev_x_range_m=(0.0, 12.0), bev_y_range_m=(-6.0, 6.0))
    small = dict(batch1)
    small["search_radius_m"] = torch.full_like(torch.as_tensor(batch1["search_radius_m"], dtype=torch.float32), 3.0)
    prob = model(small)["log_scores"].exp()  # [B, R, 32, 32] cells of 1 m around the prior
    cells = grid_cell_centers(32, 32, 16.0, 16.0, 1.0)
    outside = (cells[..., 0].abs() > 3.0 * 1.05 + 1.0) | (cells[..., 1].abs() > 3.0 * 1.05 + 1.0)
    assert prob[:, :, outside].sum() < 1e-6
    pred = model.predict(model(small))
    assert torch.all(pred.pose_in_crop[:, :2].abs() <= 3.0 * 1.05 + 1.0)
