"""Eqs. 12–14 as the paper writes them: D_cost kept per visual cell, a learned aggregation over the
cells, and γ predicted from the scene (``registration_cost: per_cell``, ``registration_gamma: scene``).

The toy: the map is a smooth random feature field; the visual cells are the map at the true pose,
except for 60 % of them, which show the map at a *decoy* pose inside the refinement window (another
place's features: a long vehicle, a reflection, a wrong lane) and which the perceptual uncertainty
U_P flags. The weighted mean over cells (the earlier design) has its deepest minimum at the decoy;
the per-cell registration, trained a few dozen steps on the toy, learns to count the reliable cells
and recovers the true (x, y, yaw).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from uvilar.model.registration import Registration, pose_l1
from uvilar.model.warp import grid_cell_centers, sample_crop, se2_apply

HM = 64  # map cells (64 m at 1 m)
VIS = grid_cell_centers(24, 24, 24.0, 12.0, 1.0).view(-1, 2)
D = 16
DECOY = 0.6  # fraction of the visual cells that show the decoy pose


def registration(cost_mode: str, gamma_mode: str = "global") -> Registration:
    return Registration(
        D,
        bins_xy=9,
        bins_yaw=5,
        range_m=2.0,
        range_rad=math.radians(4.0),
        hist_sigma_bins=1.0,
        cand_xy=7,
        cand_yaw=5,
        refine_m=1.5,
        refine_rad=math.radians(3.0),
        use_refinement=True,
        use_prior=False,
        cost_mode=cost_mode,
        gamma_mode=gamma_mode,
    )


def toy_batch(b: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    """Features, U_P, truth, coarse centre and candidates of one toy batch."""
    field = torch.randn(b, D, HM + 6, HM + 6, generator=g)
    fm = F.normalize(F.avg_pool2d(field, 7, 1), dim=1)  # [B, D, HM, HM], smooth
    lim = torch.tensor([1.0, 1.0, math.radians(2.0)])
    gt = (torch.rand(b, 3, generator=g) * 2 - 1) * lim
    sign = torch.where(torch.rand(b, 3, generator=g) < 0.5, -1.0, 1.0)
    decoy = gt + sign * torch.tensor([1.0, 1.0, math.radians(2.0)])  # inside the window around the centre
    centre = 0.5 * (gt + decoy)  # the coarse pose halfway: both poses are candidates
    pts_t = se2_apply(gt.view(b, 1, 1, 3), VIS.view(1, 1, -1, 2))
    pts_d = se2_apply(decoy.view(b, 1, 1, 3), VIS.view(1, 1, -1, 2))
    f_true = sample_crop(fm, pts_t, torch.ones(b))[:, :, 0]
    f_decoy = sample_crop(fm, pts_d, torch.ones(b))[:, :, 0]
    is_decoy = torch.rand(b, VIS.shape[0], generator=g) < DECOY
    fv = F.normalize(torch.where(is_decoy.unsqueeze(1), f_decoy, f_true), dim=1)  # [B, D, Nv]
    u = torch.where(is_decoy, 2.0, 0.0) + 0.3 * torch.randn(b, VIS.shape[0], generator=g)
    return {"fm": fm, "fv": fv, "u": u, "gt": gt, "decoy": decoy, "centre": centre}


def fine_pose(reg: Registration, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    b = t["gt"].shape[0]
    cand = reg.candidates(t["centre"])
    prior = torch.ones(cand.shape[:-1])
    d_fused = reg.fused_cost(
        t["fv"], t["fm"], VIS, torch.ones(b, VIS.shape[0]), torch.ones(b, 1, HM, HM), torch.ones(b), cand, prior, t["u"]
    )
    fine, post, _ = reg.refine(d_fused, prior, cand)
    return fine, post, cand


def train_on_toy(reg: Registration, steps: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(reg.parameters(), lr=1e-2)
    for _ in range(steps):
        t = toy_batch(6, g)
        fine, post, cand = fine_pose(reg, t)
        loss = pose_l1(fine, t["gt"], 20.0) + reg.posterior_loss(post, cand, t["gt"])
        opt.zero_grad()
        loss.backward()
        opt.step()


def errors(reg: Registration, seed: int) -> tuple[float, float]:
    """Mean |Δ position| (m) and |Δ yaw| (°) on a held-out toy batch."""
    with torch.no_grad():
        t = toy_batch(16, torch.Generator().manual_seed(seed))
        fine, _, _ = fine_pose(reg, t)
    pos = float((fine[:, :2] - t["gt"][:, :2]).norm(dim=-1).mean())
    yaw = float(torch.rad2deg((fine[:, 2] - t["gt"][:, 2]).abs()).mean())
    return pos, yaw


def test_per_cell_registration_learns_to_ignore_the_cells_of_another_place_where_the_mean_cannot() -> None:
    """Both trained 40 steps on the same toy batches; the truth and the decoy are 1.4 m / 2.8° apart."""
    results = {}
    for mode in ("per_cell", "mean"):
        torch.manual_seed(0)
        reg = registration(mode)
        train_on_toy(reg, steps=40, seed=1)
        results[mode] = errors(reg, seed=99)
    (pos_cell, yaw_cell), (pos_mean, yaw_mean) = results["per_cell"], results["mean"]
    assert pos_cell < 0.3 and yaw_cell < 0.6, results  # the truth, in x, y and yaw
    # pulled towards the decoy (measured: 0.62 m / 0.98°, halfway; per-cell 0.01 m / 0.29°)
    assert pos_mean > 0.4 and yaw_mean > 0.7, results
    assert pos_mean > 5 * pos_cell and yaw_mean > 3 * yaw_cell, results


def test_per_cell_registration_starts_as_the_weighted_mean() -> None:
    """Identity per-cell network and uniform weights at initialisation: switching the cost mode
    keeps the starting point (and the earlier results) of the refinement."""
    t = toy_batch(3, torch.Generator().manual_seed(5))
    torch.manual_seed(0)
    cell, mean = registration("per_cell"), registration("mean")
    with torch.no_grad():
        cand = cell.candidates(t["centre"])
        prior = torch.ones(cand.shape[:-1])
        args = (
            t["fv"],
            t["fm"],
            VIS,
            torch.ones(3, VIS.shape[0]),
            torch.ones(3, 1, HM, HM),
            torch.ones(3),
            cand,
            prior,
        )
        a, b = cell.fused_cost(*args, t["u"]), mean.fused_cost(*args, t["u"])
    # equal up to a per-sample constant (the near-zero initial last layer), which eq. 14's softmax ignores
    ca, cb = (x - x.flatten(1).mean(-1).view(-1, 1, 1, 1) for x in (a, b))
    assert torch.allclose(ca, cb, atol=1e-3)


def test_per_cell_prior_is_broadcast_onto_every_cell() -> None:
    """Eq. 13: λ·repeat(unsqueeze(P_uncert)) enters each cell's cost before the per-cell network, so
    a non-linear per-cell network sees it (with the mean, λ·prior is added once after averaging)."""
    t = toy_batch(2, torch.Generator().manual_seed(6))
    reg = registration("per_cell")
    reg.use_prior = True
    assert reg.cells is not None
    with torch.no_grad():
        reg.cells.cost_out.weight.normal_(std=1.0)
        reg.lam.fill_(-1.0)
        cand = reg.candidates(t["centre"])
        args = (t["fv"], t["fm"], VIS, torch.ones(2, VIS.shape[0]), torch.ones(2, 1, HM, HM), torch.ones(2), cand)
        flat, peaked = torch.ones(cand.shape[:-1]), torch.rand(cand.shape[:-1]) * 3
        delta = reg.fused_cost(*args, peaked, t["u"]) - reg.fused_cost(*args, flat, t["u"])
    # not the linear shift λ·(peaked − flat) of the mean path
    assert not torch.allclose(delta, -(peaked - flat), atol=1e-3)


def test_scene_gamma_changes_with_the_entropies_and_the_global_one_does_not() -> None:
    scene, fixed = registration("mean", "scene"), registration("mean", "global")
    sharp = F.one_hot(torch.tensor([4]), 9).float() * 0.9 + 0.1 / 9
    flat = torch.full((1, 9), 1 / 9)
    yaw_sharp = F.one_hot(torch.tensor([2]), 5).float() * 0.9 + 0.1 / 5
    yaw_flat = torch.full((1, 5), 1 / 5)
    with torch.no_grad():
        g_sharp = scene.scene_gamma(sharp, sharp, yaw_sharp)
        g_flat = scene.scene_gamma(flat, flat, yaw_flat)
        f_sharp, f_flat = fixed.scene_gamma(sharp, sharp, yaw_sharp), fixed.scene_gamma(flat, flat, yaw_flat)
    assert float((g_sharp - g_flat).abs()) > 1e-3
    assert float(g_sharp) > 0 and float(g_flat) > 0
    assert torch.equal(f_sharp, f_flat)


def test_scene_gamma_is_trained_by_the_pose_loss() -> None:
    """γ's network gets a gradient through eq. 14's softmax when the prior is on."""
    torch.manual_seed(0)
    reg = registration("per_cell", "scene")
    reg.use_prior = True
    t = toy_batch(2, torch.Generator().manual_seed(7))
    cand = reg.candidates(t["centre"])
    prior = torch.rand(cand.shape[:-1]) * 2
    px, py = torch.softmax(torch.randn(2, 9), -1), torch.softmax(torch.randn(2, 9), -1)
    pyaw = torch.softmax(torch.randn(2, 5), -1)
    d_fused = reg.fused_cost(
        t["fv"], t["fm"], VIS, torch.ones(2, VIS.shape[0]), torch.ones(2, 1, HM, HM), torch.ones(2), cand, prior, t["u"]
    )
    fine, _, _ = reg.refine(d_fused, prior, cand, reg.scene_gamma(px, py, pyaw))
    pose_l1(fine, t["gt"], 20.0).backward()
    assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in reg.gamma.parameters())
    assert reg.cells is not None
    # the per-cell weights' and costs' output layers (zero / near-zero at init, so the layers before
    # them get their gradient from the second step on)
    last = reg.cells.weight_net[2]
    assert isinstance(last, torch.nn.Conv1d)
    for p in (last.weight, reg.cells.cost_out.weight):
        assert p.grad is not None and float(p.grad.abs().sum()) > 0
