"""The assembled U-ViLAR: shapes, gradients, overfitting, ablation switches, config errors."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from uvilar.batch import Batch
from uvilar.engine.config import load_run_config
from uvilar.errors import UvilarError
from uvilar.model.uvilar_model import UViLAR, UViLARConfig

from .conftest import synthetic_batch

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("fixture", ["batch1", "batch6"])
def test_output_shapes_for_one_and_six_cameras(
    fixture: str, request: pytest.FixtureRequest, tiny: Callable[..., UViLAR]
) -> None:
    batch: Batch = request.getfixturevalue(fixture)
    model = tiny(bev_x_range_m=(-6.0, 6.0)) if fixture == "batch6" else tiny()
    out = model(batch)
    b, nv, nm = 2, 12 * 12, 32 * 32  # 32 m crop at 1 m BEV cells
    assert out["visible"].shape == (b, 12, 12)
    assert out["log_assoc"].shape == (b, nv, nm)
    assert out["hist_x"].shape == (b, 9) and out["hist_yaw"].shape == (b, 5)
    assert out["posterior"].shape == (b, 3, 5, 5) and out["candidates"].shape == (b, 3, 5, 5, 3)
    assert out["uncertainty_field"].shape == (b, 1, 12, 12)
    torch.testing.assert_close(out["log_assoc"].exp().sum(-1), torch.ones(b, nv))
    pred = model.predict(out)
    assert pred.pose_in_crop.shape == pred.sigma.shape == pred.uncertainty.shape == (b, 3)
    assert torch.all(pred.sigma >= 0) and torch.all(pred.uncertainty >= 0)
    assert pred.extras["assoc_maps"].shape == (b, 3, 32, 32)
    if fixture == "batch6":  # a surround rig sees cells behind the vehicle too
        assert out["visible"][:, -1, :].any()
    else:  # a 90° front camera sees a wedge of the forward grid, not all of it
        assert 0.2 < float(out["visible"].float().mean()) < 1.0


def test_padded_cameras_are_ignored(batch6: Batch, tiny: Callable[..., UViLAR]) -> None:
    model = tiny(bev_x_range_m=(-6.0, 6.0)).eval()
    masked = dict(batch6)
    masked["camera_valid"] = batch6["camera_valid"].clone()
    masked["camera_valid"][:, 1:] = False
    noisy = dict(masked)
    noisy["images"] = batch6["images"].clone()
    noisy["images"][:, 1:] = torch.randn_like(noisy["images"][:, 1:])
    with torch.no_grad():
        a, b = model(masked), model(noisy)
    torch.testing.assert_close(a["fv0"], b["fv0"])
    assert a["visible"].float().mean() < model(batch6)["visible"].float().mean()


def test_every_trainable_parameter_gets_a_gradient(batch1: Batch, tiny: Callable[..., UViLAR]) -> None:
    model = tiny()
    out = model(batch1)
    losses = model.loss(batch1, out)
    assert set(losses) == {"pu", "ga", "la", "hist", "joint", "coarse", "fine", "posterior", "total"}
    losses["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert missing == []


def test_posterior_loss_rewards_mass_at_the_true_pose_and_skips_truths_outside_the_window(
    tiny: Callable[..., UViLAR],
) -> None:
    model = tiny()
    coarse = torch.zeros(2, 3)
    cand = model.reg.candidates(coarse)  # [B, Ds, Hs, Ws, 3] around (0, 0, 0)
    ds, hs, ws = cand.shape[1:4]
    gt = cand[0, 1, 2, 4].unsqueeze(0).repeat(2, 1)  # a candidate off the centre in every DoF

    def peaked(k: int, i: int, j: int) -> torch.Tensor:  # a Gaussian posterior of one step around (k, i, j)
        kk, ii, jj = torch.meshgrid(torch.arange(ds), torch.arange(hs), torch.arange(ws), indexing="ij")
        logit = -0.5 * ((kk - k) ** 2 + (ii - i) ** 2 + (jj - j) ** 2).float()
        return torch.softmax(logit.flatten(), 0).view(1, ds, hs, ws).repeat(2, 1, 1, 1)

    at_truth = model.reg.posterior_loss(peaked(1, 2, 4), cand, gt)
    at_centre = model.reg.posterior_loss(peaked(ds // 2, hs // 2, ws // 2), cand, gt)
    assert float(at_truth) < float(at_centre) - 1.0
    far = gt.clone()
    far[:, 0] += 10.0  # 10 m beyond the window: no target, no loss
    assert float(model.reg.posterior_loss(peaked(1, 2, 4), cand, far)) == 0.0


def test_exact_cell_posterior_target_is_the_truths_trilinear_weights(tiny: Callable[..., UViLAR]) -> None:
    """posterior_sigma_steps 0: the target sits on the truth's 8 neighbouring candidates with its
    trilinear weights (their mean is the truth), and a posterior equal to it scores lower than the
    one-step Gaussian (``posterior_sigma_steps`` 1)."""
    model = tiny(posterior_sigma_steps=0.0)
    cand = model.reg.candidates(torch.zeros(1, 3))
    step = cand[0, 1, 1, 1] - cand[0, 0, 0, 0]
    gt = (cand[0, 1, 2, 3] + torch.tensor([0.25, 0.5, 0.75]) * step).unsqueeze(0)
    d = (cand - gt.view(1, 1, 1, 1, 3)) / step
    w = (1 - d.abs()).clamp(min=0).prod(-1)
    assert int((w > 0).sum()) == 8
    target = w / w.sum()
    mean = (target.unsqueeze(-1) * cand).flatten(1, 3).sum(1)
    torch.testing.assert_close(mean, gt)
    exact = model.reg.posterior_loss(target, cand, gt)
    wide = tiny(posterior_sigma_steps=1.0).reg.posterior_loss(
        target, cand, gt
    )  # the same posterior scored against the one-step Gaussian
    blurred = torch.softmax(-0.5 * d.pow(2).sum(-1).flatten(1), -1).view_as(target)
    assert float(exact) < float(model.reg.posterior_loss(blurred, cand, gt)) - 0.5
    assert float(wide) > float(tiny(posterior_sigma_steps=1.0).reg.posterior_loss(blurred, cand, gt))


def test_exact_cell_joint_loss_is_the_nll_of_the_true_cell(tiny: Callable[..., UViLAR]) -> None:
    """joint_sigma_bins 0 (the default): logits peaked on the truth's cell cost ≈ 0 and logits one yaw
    bin off (towards the prior) cost the full peak height; with a one-bin Gaussian target (the old
    default) being a bin off costs only ~1/σ² as much, which let the decoder keep the prior's yaw."""
    exact, blurred = tiny(), tiny(joint_sigma_bins=None, hist_sigma_bins=1.0)
    reg = exact.reg
    ny, nx = reg.cyaw.numel(), reg.cx.numel()
    k, i, j = ny // 2 + 1, nx // 2 + 1, nx // 2 - 2
    gt = torch.stack([reg.cx[i], reg.cy[j], reg.cyaw[k]]).view(1, 3)

    def peaked(kk: int) -> torch.Tensor:
        logits = torch.full((1, ny, nx, nx), -20.0)
        logits[0, kk, i, j] = 20.0
        return logits

    assert float(exact.reg.joint_loss(peaked(k), gt)) < 1e-3
    assert float(exact.reg.joint_loss(peaked(k - 1), gt)) > 39.0  # one yaw bin off (towards the prior)
    off_blurred = float(blurred.reg.joint_loss(peaked(k - 1), gt)) - float(blurred.reg.joint_loss(peaked(k), gt))
    assert 0 < off_blurred < 0.5 * float(exact.reg.joint_loss(peaked(k - 1), gt))


# the paper's equations as written (README "The paper and this code"), but eq. 4 as a scaled dot
# product: with the literal ⟨fv, fm⟩ this tiny model (dim 16) does not fit the two samples in 100 steps
# (1.44 m / 1.42 m off, against 0.01 m / 0.06 m with the scale)
PAPER = {
    "registration_cost": "per_cell",
    "registration_gamma": "scene",
    "ga_scaled_dot": True,
    "la_temperature": 1.0,
    "w_joint": 0.0,
    "w_posterior": 0.0,
    "search_prior": False,
    "pu_vote_weights": False,
    "coarse_regressor": "mlp",
    "vote_sampling": "bilinear",
}


@pytest.mark.parametrize("switches", [{}, PAPER], ids=["default", "paper"])
def test_a_tiny_model_overfits_a_tiny_batch(switches: dict[str, object], tiny: Callable[..., UViLAR]) -> None:
    batch = synthetic_batch(n=2, seed=3)
    model = tiny(**switches)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(100):
        loss = model.loss(batch, model(batch))["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        pred = model.predict(model(batch)).pose_in_crop
    err = (pred - batch["gt_pose_in_crop"]).abs()
    start = batch["gt_pose_in_crop"].abs()
    assert float(err[:, :2].max()) < 0.5, err  # priors are up to 3 m off
    assert float(err[:, :2].max()) < 0.3 * float(start[:, :2].max())
    assert float(err[:, 2].max()) < 0.03  # rad


ABLATIONS = sorted((CONFIGS / "ablations").glob("*.yaml"))


@pytest.mark.parametrize("path", ABLATIONS, ids=[p.stem for p in ABLATIONS])
def test_each_ablation_config_builds_trains_a_step_and_predicts(
    path: Path, batch1: Batch, tiny: Callable[..., UViLAR]
) -> None:
    run = load_run_config(path)
    switches = {k: v for k, v in run.model_config.items() if isinstance(v, bool)}
    assert switches, f"{path} switches nothing"
    model = tiny(**switches)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    out = model(batch1)
    losses = model.loss(batch1, out)
    losses["total"].backward()
    opt.step()
    model.eval()  # in training the refinement window is centred near the truth (random)
    pred = model.predict(model(batch1))
    assert torch.isfinite(pred.pose_in_crop).all() and pred.pose_in_crop.shape == (2, 3)
    if switches.get("association") is False:
        assert not {"pu", "ga", "la"} & set(losses)
    if switches.get("registration") is False:
        assert "fine" not in losses and "pose_fine" not in out
    if switches.get("perceptual_uncertainty") is False:
        assert "pu" not in losses and model.ga.mix is None
    if switches.get("local_association") is False:
        assert "la" not in losses and model.la is None
    if switches.get("pose_prior") is False:
        model.reg.lam.data.fill_(100.0)  # the prior weights must no longer matter
        model.reg.gamma.fill_(100.0)
        torch.testing.assert_close(model.predict(model(batch1)).pose_in_crop, pred.pose_in_crop)


def test_config_rejects_unknown_keys_and_lists_valid_ones() -> None:
    with pytest.raises(UvilarError, match=r"unknown UViLARConfig key.*'dimm'.*valid keys:.*dim"):
        UViLARConfig.from_dict({"dimm": 3})
    with pytest.raises(UvilarError, match="in_channels is unset"):
        UViLAR(UViLARConfig())
    cfg = UViLARConfig.from_dict({"bev_x_range_m": [0, 8]})
    assert cfg.bev_x_range_m == (0, 8) and UViLARConfig.from_dict(cfg.to_dict()) == cfg


def test_map_resolution_mismatch_is_a_clear_error(batch1: Batch, tiny: Callable[..., UViLAR]) -> None:
    model = tiny(map_resolution_m=0.25)
    with pytest.raises(UvilarError, match=r"map_resolution_m 0\.5 differs"):
        model(batch1)
