"""Soft targets, histograms, entropies and the association losses against hand-computed values."""

from __future__ import annotations

import math

import torch

from uvilar.model.association import (
    GlobalAssociation,
    LocalAssociation,
    PerceptualUncertainty,
    adaptive_sigma,
    soft_targets,
    support_window,
)
from uvilar.model.layers import PositiveScale
from uvilar.model.registration import (
    PoseDecoder,
    Registration,
    entropy,
    gaussian_histogram_target,
    interp_hist,
)
from uvilar.model.warp import grid_cell_centers


def test_truncated_gaussian_soft_targets_by_hand() -> None:
    cells = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    point = torch.tensor([[[0.0, 0.0]]])
    g = soft_targets(point, cells, torch.tensor([1.0]))[0, 0]
    # d = 0, 1, 2 are within 3σ; d = 4 > 3σ is cut
    w = torch.tensor([1.0, math.exp(-0.5), math.exp(-2.0), 0.0])
    torch.testing.assert_close(g, w / w.sum())
    valid = torch.tensor([[True, False, True, True]])
    g = soft_targets(point, cells, torch.tensor([1.0]), valid)[0, 0]
    w2 = torch.tensor([1.0, 0.0, math.exp(-2.0), 0.0])
    torch.testing.assert_close(g, w2 / w2.sum())


def test_windowed_targets_equal_the_dense_ones() -> None:
    from uvilar.model.warp import grid_cell_centers

    hm, res = 12, 1.0
    cells = grid_cell_centers(hm, hm, 6.0, 6.0, res).view(-1, 2)
    pts = torch.tensor([[[0.3, -0.7], [5.6, 5.9], [-2.2, 3.1]]])  # one near a corner of the grid
    sigma = torch.tensor([0.6, 1.0, 1.3])
    valid = torch.rand(1, hm * hm) > 0.2
    dense = soft_targets(pts, cells, sigma, valid)
    idx, inside = support_window(pts, hm, res, math.ceil(3 * 1.3 / res) + 1)
    ok = inside & torch.gather(valid, 1, idx.flatten(1)).view_as(idx)
    win = soft_targets(pts, cells[idx], sigma, ok)
    scattered = torch.zeros_like(dense).scatter_add_(2, idx, win * ok)
    torch.testing.assert_close(scattered, dense)


def test_adaptive_sigma_grows_with_range() -> None:
    s = adaptive_sigma(torch.tensor([[0.0, 0.0], [3.0, 4.0]]), 0.5, 0.1)
    torch.testing.assert_close(s, torch.tensor([0.5, 1.0]))


def test_entropy_by_hand() -> None:
    torch.testing.assert_close(entropy(torch.full((4,), 0.25)), torch.tensor(math.log(4)))
    p = torch.tensor([0.5, 0.25, 0.25])
    torch.testing.assert_close(entropy(p), torch.tensor(1.5 * math.log(2)))
    torch.testing.assert_close(entropy(torch.tensor([1.0, 0.0])), torch.tensor(0.0))


def test_gaussian_histogram_target_by_hand() -> None:
    centres = torch.tensor([-1.0, 0.0, 1.0, 2.0])
    t = gaussian_histogram_target(torch.tensor([0.0]), centres, 1.0)[0]
    w = torch.tensor([math.exp(-0.5), 1.0, math.exp(-0.5), math.exp(-2.0)])
    torch.testing.assert_close(t, w / w.sum())


def test_exact_cell_histogram_target_is_linear_interpolation() -> None:
    centres = torch.tensor([-1.0, 0.0, 1.0, 2.0])
    t = gaussian_histogram_target(torch.tensor([0.25, 2.0, 5.0]), centres, 0.0)
    torch.testing.assert_close(t, torch.tensor([[0.0, 0.75, 0.25, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]))
    torch.testing.assert_close((t * centres).sum(-1), torch.tensor([0.25, 2.0, 2.0]))  # clamped into the range


def test_joint_prior_interpolation_is_exact_on_bins_and_linear_between() -> None:
    p = torch.tensor([[0.1, 0.2, 0.3, 0.4]])
    centres = torch.tensor([0.0, 1.0, 2.0, 3.0])
    out = interp_hist(p, centres, torch.tensor([[0.0, 2.0, 2.5, -0.5, 3.5]]))
    torch.testing.assert_close(out, torch.tensor([[0.1, 0.3, 0.35, 0.05, 0.2]]))
    reg = Registration(
        4,
        bins_xy=3,
        bins_yaw=3,
        range_m=1.0,
        range_rad=0.1,
        hist_sigma_bins=1.0,
        cand_xy=3,
        cand_yaw=3,
        refine_m=0.5,
        refine_rad=0.05,
        use_refinement=True,
        use_prior=True,
    )
    px = torch.tensor([[0.2, 0.5, 0.3]])
    cand = reg.candidates(torch.zeros(1, 3))
    prior = reg.joint_prior(px, px, px, cand)
    # product of the three 1-D interpolations, renormalized so that the mean over candidates is 1
    assert abs(float(prior.mean()) - 1.0) < 1e-5
    assert prior[0, 1, 1, 1] == prior.max()  # the centre bin (0.5³) is the most likely


def test_heteroscedastic_loss_by_hand() -> None:
    pred = torch.tensor([0.2, 0.6]).view(1, 2, 1, 1)
    target = torch.tensor([0.0, 1.0]).view(1, 2, 1, 1)
    u = torch.tensor([0.5]).view(1, 1, 1, 1)
    loss = PerceptualUncertainty.loss(pred, target, u, torch.ones(1, 1, 1, dtype=torch.bool))
    l1 = (0.2 + 0.4) / 2
    torch.testing.assert_close(loss, torch.tensor(math.exp(-0.5) * l1 + 2 * 0.5))
    # the loss is smallest where U = log(|F − F̂| / 2)
    us = torch.linspace(-4, 1, 501)
    vals = torch.stack(
        [
            PerceptualUncertainty.loss(pred, target, v.view(1, 1, 1, 1), torch.ones(1, 1, 1, dtype=torch.bool))
            for v in us
        ]
    )
    assert abs(float(us[vals.argmin()]) - math.log(l1 / 2)) < 0.02


def test_global_association_cross_entropy_by_hand() -> None:
    log_p = torch.log(torch.tensor([[[0.5, 0.25, 0.25]]]))
    target = torch.tensor([[[0.0, 1.0, 0.0]]])
    loss = GlobalAssociation.loss(log_p, target, torch.ones(1, 1, dtype=torch.bool))
    torch.testing.assert_close(loss, torch.tensor(math.log(4)))


def test_uncertainty_aware_similarity_uses_the_tiled_field() -> None:
    ga = GlobalAssociation(use_uncertainty=True)
    fv, fm = torch.randn(1, 4, 2, 2), torch.randn(1, 4, 3, 3)
    valid = torch.ones(1, 9, dtype=torch.bool)
    s0, _ = ga(fv, fm, torch.zeros(1, 1, 2, 2), valid)
    s1, _ = ga(fv, fm, torch.full((1, 1, 2, 2), 5.0), valid)
    assert s0.shape == (1, 4, 9) and torch.all(s0 >= 0)  # ReLU output
    assert not torch.allclose(s0, s1)  # U_P changes S_uncert row-wise


def test_local_association_prefers_matching_features() -> None:
    la = LocalAssociation(dim=8, out_dim=8, anchors_per_side=1, window_px=4, points=6, temperature=0.1)
    with torch.no_grad():  # make both train-only encoders the identity
        for enc in (la.enc_v, la.enc_m):
            enc[0].weight.copy_(torch.eye(8).view(8, 8, 1, 1))
            enc[0].bias.zero_()
            enc[2].weight.copy_(torch.eye(8).view(8, 8, 1, 1))
            enc[2].bias.zero_()
    fm = torch.rand(1, 8, 4, 4)  # ≥ 0 so the ReLU in the encoders keeps it
    from uvilar.model.warp import grid_cell_centers, sample_crop

    pts = grid_cell_centers(4, 4, 2.0, 2.0, 1.0).view(1, 16, 2)
    fv_match = sample_crop(fm, pts.view(1, 4, 4, 2), 1.0)
    valid = torch.ones(1, 16, dtype=torch.bool)
    good = la.loss(fv_match, fm, pts, valid, torch.tensor([1.0]))
    bad = la.loss(torch.rand(1, 8, 4, 4), fm, pts, valid, torch.tensor([1.0]))
    assert float(good.detach()) < float(bad.detach())
    assert float(good.detach()) < math.log(6)  # better than chance over K = 6 pairs


def test_windowed_votes_equal_votes_over_the_whole_map() -> None:
    """The pose decoder's vote window must hold every position a cell can vote from: values and
    gradients equal sampling the whole map, for ranges whose window is smaller than the map."""
    torch.manual_seed(0)
    pts = grid_cell_centers(32, 32, 32.0, 16.0, 1.0).view(-1, 2)
    dec = PoseDecoder(9)
    for hm, range_m, range_deg in ((64, 4.0, 4.0), (64, 2.0, 10.0), (48, 4.0, 4.0)):
        b = 2
        log_p = torch.log_softmax(torch.randn(b, pts.shape[0], hm * hm) * 3, -1).requires_grad_()
        res = torch.full((b,), 1.0)
        cxy = torch.linspace(-range_m, range_m, 17)
        cyaw = torch.linspace(-math.radians(range_deg), math.radians(range_deg), 9)
        w = torch.rand(b, pts.shape[0])
        win = dec.votes(log_p, hm, res, pts, w, cxy, cxy, cyaw, window=True)
        (g_win,) = torch.autograd.grad(win.sum(), log_p)
        dense = dec.votes(log_p, hm, res, pts, w, cxy, cxy, cyaw, window=False)
        (g_dense,) = torch.autograd.grad(dense.sum(), log_p)
        assert float(dense.detach().abs().mean()) > 0.1  # the votes are not trivially zero
        # float32 rounding of the two coordinate paths, amplified by the curvature correction
        assert torch.allclose(win, dense, atol=2e-4)
        assert torch.allclose(g_win, g_dense, atol=1e-6)


def test_positive_scale_moves_by_orders_of_magnitude_under_adam() -> None:
    """A plain scalar moves by ≈ lr per Adam step; the log-space scale must be able to grow 10×
    in a few hundred steps at lr 1e-3 (softmax temperatures had stayed at their initial values)."""
    scale = PositiveScale(10.0)
    assert abs(scale().item() - 10.0) < 1e-4
    plain = torch.nn.Parameter(torch.tensor(10.0))
    opt = torch.optim.Adam([*scale.parameters(), plain], lr=1e-3)
    for _ in range(300):
        loss = (scale() - 1000.0) ** 2 + (plain - 1000.0) ** 2
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert plain.item() < 11.0
    assert scale().item() > 100.0
    scale.fill_(3.0)
    assert abs(scale().item() - 3.0) < 1e-4


def test_cosine_association_peaks_on_perfect_features_where_the_dot_product_stays_flat() -> None:
    # perfect features: each visual cell equals its map cell; norms as measured after 200 training
    # steps (|fv| ≈ √D from the view transform's LayerNorm, |fm| ≈ 1.7)
    torch.manual_seed(0)
    d, nm = 32, 64 * 64
    fm = torch.nn.functional.normalize(torch.randn(1, d, 64, 64), dim=1)
    truth = torch.randint(0, nm, (50,))
    fv = fm.flatten(2)[:, :, truth].view(1, d, 5, 10)
    valid = torch.ones(1, nm, dtype=torch.bool)
    rows = torch.arange(50)
    _, log_dot = GlobalAssociation(use_uncertainty=False)(fv * math.sqrt(d), fm * 1.7, None, valid)
    ga = GlobalAssociation(use_uncertainty=False, cosine_scale=10.0)
    _, log_cos = ga(fv, fm, None, valid)
    p_dot, p_cos = log_dot[0, rows, truth].exp(), log_cos[0, rows, truth].detach().exp()
    assert float(p_dot.median()) < 20 / nm  # within a few times the uniform: eq. 7 cannot fall
    assert float(p_cos.median()) > 0.3
    # the temperature is learned: eq. 7 on the true cells pulls it up
    (-log_cos[0, rows, truth].mean()).backward()
    assert ga.scale is not None and float(ga.scale.log.grad) < 0
