"""Each stage of U-ViLAR fed *perfect* evidence must recover a known pose offset in x, y and yaw.

A stage that cannot do this with hand-made inputs (the true association, the map features at
the true pose) cannot learn it in any number of steps. The geometry is the demo's: a 32 m × 32 m
visual BEV ahead of the vehicle at 1 m cells, an 80 m map crop, fine-setting histogram ranges.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch
import torch.nn.functional as F

from uvilar.batch import Batch
from uvilar.model.association import LocalAssociation, adaptive_sigma, soft_targets
from uvilar.model.fusion import CrossModalFusion
from uvilar.model.registration import Registration
from uvilar.model.uvilar_model import UViLAR
from uvilar.model.warp import grid_cell_centers, sample_crop, se2_apply

from .conftest import synthetic_batch

HM = 80  # map BEV cells (80 m at 1 m)
VIS = grid_cell_centers(32, 32, 32.0, 16.0, 1.0).view(-1, 2)
CELLS = grid_cell_centers(HM, HM, HM / 2, HM / 2, 1.0).view(-1, 2)


def fine_registration(**kw: object) -> Registration:
    args: dict[str, object] = {
        "dim": 16,
        "bins_xy": 17,
        "bins_yaw": 9,
        "range_m": 4.0,
        "range_rad": math.radians(4.0),
        "hist_sigma_bins": 1.0,
        "cand_xy": 7,
        "cand_yaw": 5,
        "refine_m": 1.5,
        "refine_rad": math.radians(3.0),
        "use_refinement": True,
        "use_prior": False,
    }
    return Registration(**{**args, **kw})  # type: ignore[arg-type]


def true_poses(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 3, generator=g) * 2 - 1
    return u * torch.tensor([2.0, 2.0, math.radians(3.0)])


def perfect_log_assoc(gt: torch.Tensor) -> torch.Tensor:
    """log of the GA targets themselves (eq. 6): what a perfectly trained association would output."""
    pts = se2_apply(gt.view(-1, 1, 3), VIS.unsqueeze(0))
    g = soft_targets(pts, CELLS, adaptive_sigma(VIS, 1.0, 0.03))
    return torch.log(g.clamp(min=1e-12))


def slope(pred: torch.Tensor, truth: torch.Tensor) -> float:
    """Least-squares slope of pred against truth (1 = follows the truth, 0 = stays at the prior)."""
    t = truth - truth.mean()
    return float((t * (pred - pred.mean())).sum() / (t * t).sum())


def decode(
    reg: Registration, gt: torch.Tensor, weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    b = gt.shape[0]
    w = torch.ones(b, VIS.shape[0]) if weights is None else weights
    votes = reg.decoder.votes(perfect_log_assoc(gt), HM, torch.ones(b), VIS, w, reg.cx, reg.cy, reg.cyaw)
    return votes, reg.decoder(votes, reg.cx, reg.cy, reg.cyaw)


def test_pose_decoder_fed_a_perfect_association_recovers_x_y_and_yaw() -> None:
    """Before: a mean log-likelihood at unit scale, marginal-mean read-out and bilinear lattice
    bias gave a yaw slope of 0.08 (heading stays at the prior)."""
    torch.manual_seed(0)
    reg = fine_registration()
    gt = true_poses(24, seed=1)
    with torch.no_grad():
        _, joint = decode(reg, gt)
        coarse = reg.joint_mode(joint)
        _, _, pyaw = reg.histograms(joint)
    for d in range(3):
        assert slope(coarse[:, d], gt[:, d]) > 0.8, (d, slope(coarse[:, d], gt[:, d]))
    assert (coarse[:, 2] - gt[:, 2]).abs().mean() < math.radians(0.5)
    assert (coarse[:, :2] - gt[:, :2]).abs().mean() < 0.3
    # the evidence is sharp: the yaw histogram is far from uniform
    assert float(pyaw.max(-1).values.mean()) > 3.0 / reg.cyaw.numel()


def test_argmax_yaw_is_not_pinned_to_the_prior_bin() -> None:
    """Visual and map cell centres coincide only at the prior's yaw with whole-cell shifts;
    bilinear sampling of a peaked log P favoured it (96 % of frames in the centre bin)."""
    reg = fine_registration()
    gt = true_poses(24, seed=2)
    with torch.no_grad():
        votes, _ = decode(reg, gt)
    step = float(reg.cyaw[1] - reg.cyaw[0])
    k = votes.flatten(2).amax(-1).argmax(-1)  # the raw votes' argmax yaw bin
    true_k = torch.round((gt[:, 2] - reg.cyaw[0]) / step).long()
    centre = reg.cyaw.numel() // 2
    assert (k == centre).float().mean() <= (true_k == centre).float().mean() + 0.1
    assert (k - true_k).abs().max() <= 1


@pytest.mark.parametrize("cost_mode", ["mean", "per_cell"])
def test_registration_fed_perfect_features_recovers_an_offset(cost_mode: str) -> None:
    """Map features at the true pose are the visual features; the refinement around a coarse pose
    that is off by up to a histogram bin must find the truth (cost scale 7.5 gave slope 0.21), with
    the mean over cells and with eq. 13's per-cell cost (untrained: its initial aggregation)."""
    torch.manual_seed(0)
    reg = fine_registration(cost_mode=cost_mode)
    b, d = 16, 16
    fm = F.normalize(F.avg_pool2d(torch.randn(b, d, HM + 4, HM + 4), 5, 1), dim=1)  # a smooth random field
    gt = true_poses(b, seed=3)
    pts = se2_apply(gt.view(b, 1, 1, 3), VIS.view(1, 1, -1, 2))
    fv = F.normalize(sample_crop(fm, pts, torch.ones(b))[:, :, 0], dim=1)  # [B, D, Nv]
    coarse = gt + (torch.rand(b, 3) * 2 - 1) * torch.tensor([0.5, 0.5, math.radians(1.0)])
    cand = reg.candidates(coarse)
    with torch.no_grad():
        prior = torch.ones(cand.shape[:-1])
        cost = reg.fused_cost(
            fv, fm, VIS, torch.ones(b, VIS.shape[0]), torch.ones(b, 1, HM, HM), torch.ones(b), cand, prior
        )
        fine, _, _ = reg.refine(cost, prior, cand)
    for k in range(3):
        assert slope(fine[:, k] - coarse[:, k], gt[:, k] - coarse[:, k]) > 0.8
    assert (fine[:, 2] - gt[:, 2]).abs().mean() < math.radians(0.3)
    assert (fine[:, :2] - gt[:, :2]).abs().mean() < 0.15


def test_perceptual_uncertainty_changes_the_decoder_output(tiny: Callable[..., UViLAR]) -> None:
    """U_P tiled into S_uncert is constant along each row and cancels in the softmax; it must act
    on the votes: cells the model is unsure of count less."""
    reg = fine_registration()
    gt = true_poses(4, seed=4)
    with torch.no_grad():
        _, plain = decode(reg, gt)
        w = torch.ones(4, VIS.shape[0])
        w[:, VIS[:, 0] > 16] = math.exp(-4.0)  # far cells uncertain
        _, weighted = decode(reg, gt, w)
    assert float((plain - weighted).abs().max()) > 1.0

    model = tiny()
    batch = synthetic_batch(2, seed=5)
    model.eval()
    assert model.pu is not None
    head = model.pu.unc[-1]
    assert isinstance(head, torch.nn.Conv2d)
    with torch.no_grad():
        head.weight.zero_()
        a = model(batch)["joint_logits"]
        head.weight.normal_(std=5.0)
        b = model(batch)["joint_logits"]
    assert float((a - b).abs().max()) > 1e-4  # it cancelled to 5e-7 when U_P only entered S_uncert


def test_pu_vote_weights_off_leaves_the_votes_equal(tiny: Callable[..., UViLAR]) -> None:
    """``pu_vote_weights: false`` (the experiment of heading-experiments.md v16): with the similarity
    made independent of U_P, changing U_P moves the joint logits only through the vote weights."""
    batch = synthetic_batch(2, seed=5)
    moved = {}
    for on in (True, False):
        model = tiny(pu_vote_weights=on).eval()
        assert model.pu is not None and model.ga.mix is not None
        head = model.pu.unc[-1]
        assert isinstance(head, torch.nn.Conv2d)
        with torch.no_grad():
            model.ga.mix.weight[0, 1].zero_()  # S_uncert = ReLU(S + bias): no U_P in it
            head.weight.zero_()
            a = model(batch)["joint_logits"]
            head.weight.normal_(std=5.0, generator=torch.Generator().manual_seed(0))
            b = model(batch)["joint_logits"]
        moved[on] = float((a - b).abs().max())
    assert moved[True] > 1e-4 and moved[False] < 1e-5


def test_vote_confidence_weighs_the_votes_and_is_trained_by_the_pose_loss(tiny: Callable[..., UViLAR]) -> None:
    """``vote_confidence``: a learned per-cell confidence multiplies each cell's vote and cost
    weight. Muting half of the cells must move the joint logits, and the joint and posterior
    losses (the pose losses, not the segmentation or association terms) must reach its weights."""
    batch = synthetic_batch(2, seed=7)
    model = tiny(vote_confidence=True, pu_vote_weights=False)
    assert model.confidence is not None
    with torch.no_grad():
        model.eval()
        a = model(batch)
        model.confidence.bias.fill_(-20.0)  # every cell muted except the ones the weight lifts
        model.confidence.weight.zero_()
        model.confidence.weight[0, 0] = 40.0  # cells with a positive first channel keep their vote
        b = model(batch)
    assert float((a["joint_logits"] - b["joint_logits"]).abs().max()) > 1e-3
    assert float((a["cost"] - b["cost"]).abs().max()) > 1e-4
    model = tiny(vote_confidence=True, pu_vote_weights=False).train()
    assert model.confidence is not None
    out = model(batch)
    losses = model.loss(batch, out)
    (losses["joint"] + losses["posterior"]).backward()
    g = model.confidence.weight.grad
    assert g is not None and float(g.abs().sum()) > 0


def test_local_association_samples_the_map_bev_at_its_own_resolution(tiny: Callable[..., UViLAR]) -> None:
    """fm0 is on the BEV grid (1 m) while the crop may be 0.5 m/px: sampled at the crop's resolution
    the pairs were twice as far apart. With visual features that are the map's at the true
    points, the contrastive loss must be near its minimum."""
    model = tiny()  # map_resolution_m 0.5, BEV 1 m
    batch = synthetic_batch(2, seed=6)
    assert float(batch["map_resolution_m"][0]) == 0.5
    out = model(batch)
    b = out["fm0"].shape[0]
    gt = batch["gt_pose_in_crop"].float()
    gt_pts = se2_apply(gt.view(b, 1, 3), model.vis_points.unsqueeze(0))
    fm0 = F.avg_pool2d(torch.randn_like(out["fm0"]) * 3, 3, 1, 1)
    fv0 = sample_crop(fm0, gt_pts.view(b, model.hv, model.wv, 2), torch.full((b,), 1.0))
    la = model.la
    assert la is not None
    with torch.no_grad():  # identity encoders: the loss then compares the raw features
        for enc in (la.enc_v, la.enc_m):
            enc[0].weight.copy_(torch.eye(enc[0].weight.shape[0]).view_as(enc[0].weight))
            enc[0].bias.zero_()
            enc[2].weight.zero_()
            enc[2].weight[:, : enc[2].weight.shape[0], 0, 0] = torch.eye(enc[2].weight.shape[0])
            enc[2].bias.zero_()
    torch.manual_seed(0)
    loss = model.loss(batch, {**out, "fv0": fv0, "fm0": fm0})["la"] / model.config.w_la
    chance = math.log(model.config.la_points)
    assert float(loss.detach()) < 0.5 * chance, (float(loss.detach()), chance)


def test_local_association_draws_distinct_cells_per_window() -> None:
    la = LocalAssociation(8, 8, anchors_per_side=2, window_px=4, points=16, temperature=0.1)
    torch.manual_seed(0)
    idx = la.sample_indices(12, 12, torch.device("cpu"))
    assert idx.shape == (4, 16)
    for row in idx:
        assert row.unique().numel() == row.numel()


def test_reloc_refinement_window_spans_coarse_bins_and_its_loss_is_active_at_initialisation(
    tiny: Callable[..., UViLAR],
) -> None:
    """In reloc a histogram bin is 2 m / 4°; the window must cover two of them, and at
    initialisation (coarse pose at the prior, truth far away) the posterior loss must still have a
    target for most samples (it had none for 99.9 %)."""
    model = tiny(
        pose_range_m=16.0,
        pose_bins_xy=17,
        pose_range_deg=16.0,
        pose_bins_yaw=9,
        refine_range_m=None,
        refine_range_deg=None,
    )
    rm, rrad = model.config.refine_window()
    assert rm >= 4.0 - 1e-6 and math.degrees(rrad) >= 8.0 - 1e-6
    batch: Batch = synthetic_batch(2, seed=7)
    far = batch["gt_pose_in_crop"].clone()
    far[:, :2] += torch.tensor([[9.0, -7.0], [-11.0, 5.0]])
    far[:, 2] += torch.tensor([0.2, -0.15])
    batch = {**batch, "gt_pose_in_crop": far}
    model.train()
    out = model(batch)
    d = (out["candidates"] - far.view(-1, 1, 1, 1, 3)).abs()
    step = torch.tensor([2 * rm / (model.config.cand_xy - 1)] * 2 + [2 * rrad / (model.config.cand_yaw - 1)])
    assert bool(((d / step).amin(dim=(1, 2, 3)) <= 1.0).all())
    assert float(model.loss(batch, out)["posterior"].detach()) > 0
    model.eval()  # at inference the window is centred on the coarse pose, whatever the truth
    out = model(batch)
    torch.testing.assert_close(out["refine_centre"], out["pose_coarse"])


def test_sigma_says_lost_when_the_coarse_histogram_is_broad() -> None:
    """The posterior's spread is capped by its window; σ must grow to the coarse histogram's
    spread when that histogram puts little mass in the window (reloc: ±16 m, window ±4 m)."""
    reg = fine_registration(range_m=16.0, range_rad=math.radians(16.0), refine_m=4.0, refine_rad=math.radians(8.0))
    b = 2
    post_std = torch.tensor([[0.2, 0.2, 0.01]] * b)
    fine = torch.zeros(b, 3)
    peaked = [F.one_hot(torch.tensor([c.numel() // 2] * b), c.numel()).float() for c in (reg.cx, reg.cy, reg.cyaw)]
    flat = [torch.full((b, c.numel()), 1.0 / c.numel()) for c in (reg.cx, reg.cy, reg.cyaw)]
    s_peak = reg.mixture_sigma(fine, post_std, fine, *peaked)
    s_flat = reg.mixture_sigma(fine, post_std, fine, *flat)
    torch.testing.assert_close(s_peak, post_std, atol=1e-4, rtol=1e-4)
    assert bool((s_flat[:, :2] > 6.0).all()) and bool((s_flat[:, 2] > math.radians(6.0)).all())


def test_fusion_cross_attention_carries_no_shared_positions() -> None:
    """Visual and map positions coincide at the prior; in the cross-attention they let a visual
    cell copy the map cell at the prior. Only the self-attention may see positions."""
    fusion = CrossModalFusion(16, 2, 1, 1)
    seen: list[float] = []

    def spy(module: torch.nn.Module, args: tuple[torch.Tensor, ...]) -> None:
        seen.append(float(args[1].abs().max()) + float(args[3].abs().max()))

    for k in (2, 3):  # the two cross-attention blocks of the layer
        fusion.blocks[k].register_forward_pre_hook(spy)
    pos_v = grid_cell_centers(4, 4, 4.0, 2.0, 1.0) / 4
    pos_m = grid_cell_centers(6, 6, 3.0, 3.0, 1.0) / 4
    fusion(torch.randn(1, 16, 4, 4), pos_v, torch.randn(1, 16, 6, 6), pos_m)
    assert seen == [0.0, 0.0]


def test_fusion_map_side_cannot_know_where_the_prior_put_the_map() -> None:
    """The crop is centred at the prior: any map-cell position inside the fusion leaks it. Moving
    the map's cells around (here: a random permutation) must move the fused map features with
    them and leave the fused visual features unchanged; with positions on the map side (the
    earlier fusion) neither holds."""
    torch.manual_seed(0)
    pos_v = grid_cell_centers(4, 4, 4.0, 2.0, 1.0) / 4
    pos_m = grid_cell_centers(6, 6, 3.0, 3.0, 1.0) / 4
    fv, fm = torch.randn(1, 16, 4, 4), torch.randn(1, 16, 6, 6)
    perm = torch.randperm(36)
    fm_perm = fm.flatten(2)[..., perm].view_as(fm)

    def fused(f: CrossModalFusion, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            return f(fv, pos_v, m, pos_m)

    fusion = CrossModalFusion(16, 2, 1, 1).eval()
    v0, m0 = fused(fusion, fm)
    v1, m1 = fused(fusion, fm_perm)
    torch.testing.assert_close(v1, v0, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(m1.flatten(2), m0.flatten(2)[..., perm], atol=1e-5, rtol=1e-5)
    leaky = CrossModalFusion(16, 2, 1, 1, map_positions=True).eval()
    leaky.load_state_dict(fusion.state_dict())
    v0, _ = fused(leaky, fm)
    v1, _ = fused(leaky, fm_perm)
    assert float((v1 - v0).abs().max()) > 1e-3


def test_yaw_is_read_from_the_joint_mode_not_the_marginal_mean() -> None:
    """Yaw and lateral offset trade off along a ridge of the joint posterior; its marginal yaw
    histogram is nearly flat, so the marginal mean returns the box centre (the prior). The read-out
    must follow the ridge's peak."""
    reg = fine_registration()
    nphi, nxy = reg.cyaw.numel(), reg.cx.numel()
    k = torch.arange(nphi).view(-1, 1, 1).float()
    j = torch.arange(nxy).view(1, 1, -1).float()
    ridge = -((j - nxy // 2 - (k - nphi // 2)) ** 2) * 4.0  # lateral shift ∝ yaw offset
    peak = -0.05 * (k - (nphi // 2 + 2)) ** 2  # the best pose: two yaw bins off the prior
    logits = (ridge + peak).expand(nphi, nxy, nxy).unsqueeze(0)
    mode = reg.joint_mode(logits)[0]
    _, _, pyaw = reg.histograms(logits)
    marginal_mean = float((pyaw[0] * reg.cyaw).sum())
    truth = float(reg.cyaw[nphi // 2 + 2])
    assert abs(float(mode[2]) - truth) < 0.5 * reg.step_yaw
    assert abs(marginal_mean) < 0.5 * abs(truth)


def test_stage_slopes_name_the_stage_that_loses_the_evidence() -> None:
    from uvilar.model.diagnostics import stage_slopes

    gt = true_poses(40, seed=9).double()
    rows = []
    for g in gt.tolist():  # votes and joint follow the truth; the histograms return the prior
        rows.append({"gt_pose_in_crop": g, "stage_pose": [g, [0.9 * v for v in g], [0.0, 0.0, 0.0], g, g]})
    s = stage_slopes(rows)
    assert abs(s["yaw_slope/votes"] - 1) < 1e-9 and abs(s["yaw_slope/joint"] - 0.9) < 1e-9
    assert s["yaw_slope/histograms"] == 0 and math.isnan(s["yaw_corr/histograms"])
    assert abs(s["x_slope/fine"] - 1) < 1e-9


def test_predictions_carry_each_stage_pose(tiny: Callable[..., UViLAR]) -> None:
    model = tiny()
    model.eval()
    with torch.no_grad():
        pred = model.predict(model(synthetic_batch(2, seed=8)))
    stages = pred.extras["stage_pose"]
    assert stages.shape == (2, 5, 3)
    torch.testing.assert_close(stages[:, -1], pred.pose_in_crop)


def test_without_evidence_the_search_prior_keeps_the_pose_at_the_prior() -> None:
    """Noise-only votes: without the search prior the joint mode jumps to the noisiest bin
    anywhere in the box (worse than the prior); with a learned prior width the read-out stays near it."""
    torch.manual_seed(0)
    reg = fine_registration()
    votes = torch.randn(32, reg.cyaw.numel(), reg.cx.numel(), reg.cy.numel()) * 0.01
    assert reg.decoder.prior_sd is not None
    with torch.no_grad():
        for m, v in zip(reg.decoder.prior_sd, (1.0, 1.0, math.radians(1.0)), strict=True):
            m.fill_(v)  # widths a training run learns on fine noise (≈ 1 m, 1°)
        with_prior = reg.joint_mode(reg.decoder(votes, reg.cx, reg.cy, reg.cyaw))
        without = reg.joint_mode(reg.decoder(votes))
    assert float(with_prior[:, :2].abs().mean()) < 0.5 * float(without[:, :2].abs().mean())
    assert float(with_prior[:, 2].abs().mean()) < 0.5 * float(without[:, 2].abs().mean())


def test_flat_evidence_reads_out_at_the_prior_not_a_box_corner() -> None:
    reg = fine_registration(search_prior=False)
    mode = reg.joint_mode(torch.zeros(2, reg.cyaw.numel(), reg.cx.numel(), reg.cy.numel()))
    assert float(mode.abs().max()) < 1e-6


def test_samples_with_different_visible_counts_train_and_predict(tiny: Callable[..., UViLAR]) -> None:
    model = tiny()
    batch = synthetic_batch(2, seed=11)
    out = model(batch)
    vis = out["visible"].clone()
    vis[1] = False  # the second sample sees nothing
    with torch.no_grad():
        torch.testing.assert_close(model(batch)["visible"], out["visible"])
    model.view.forward = (lambda f: lambda *a, **k: (f(*a, **k)[0], vis))(model.view.forward)  # type: ignore[method-assign]
    out = model(batch)
    losses = model.loss(batch, out)
    losses["total"].backward()
    assert torch.isfinite(losses["total"])
    model.eval()
    with torch.no_grad():
        pred = model.predict(model(batch))
    assert torch.isfinite(pred.pose_in_crop).all() and torch.isfinite(pred.sigma).all()


def test_config_values_that_would_fail_later_are_refused_by_name() -> None:
    import pytest

    from uvilar.errors import UvilarError
    from uvilar.model.uvilar_model import UViLARConfig

    for key, value in (
        ("refine_range_m", 0.0),
        ("assoc_cell_m", -1.0),
        ("vote_scale_init", 0.0),
        ("cand_xy", 1),
        ("w_joint", -1.0),
    ):
        with pytest.raises(UvilarError, match=key):
            UViLARConfig.from_dict({key: value})
