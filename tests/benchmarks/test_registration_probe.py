"""benchmarks/registration_probe.py: its read-outs of a registration posterior must be the ones it names,
or its statement "the refinement returns the window's centre" would say nothing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from uvilar.model.uvilar_config import UViLARConfig
from uvilar.model.uvilar_model import UViLAR
from uvilar.model.warp import sample_crop, se2_apply

from .conftest import load_benchmark

DS, HS = 5, 7


@pytest.fixture(scope="module")
def probe():
    return load_benchmark("registration_probe")


def window(n: int, centre: np.ndarray) -> np.ndarray:
    """Candidates [N, Ds, Hs, Ws, 3] around ``centre`` [N, 3]: ±1.5 m, ±3° (the demo's window)."""
    yaw, x, y = np.meshgrid(
        np.radians(np.linspace(-3, 3, DS)), np.linspace(-1.5, 1.5, HS), np.linspace(-1.5, 1.5, HS), indexing="ij"
    )
    off = np.stack([x, y, yaw], -1)
    return centre.reshape(n, 1, 1, 1, 3) + off[None]


def test_a_peaked_posterior_is_read_at_its_peak_and_a_flat_yaw_at_the_centre(probe) -> None:
    n = 3
    centre = np.array([[0.2, -0.1, 0.01], [0.0, 0.0, 0.0], [-0.3, 0.4, -0.02]])
    cand = window(n, centre)
    post = np.zeros((n, DS, HS, HS))
    post[0, 4, 1, 5] = 1.0  # all mass on one off-centre candidate
    post[1, :, HS // 2, HS // 2] = 1.0 / DS  # flat over yaw at the centre position
    post[2, DS // 2, HS // 2, HS // 2] = 1.0  # the centre
    fine = (post[..., None] * cand).reshape(n, -1, 3).sum(1)
    hist = np.full((n, 9), 1.0 / 9)
    poses, stats = probe.readouts(cand, post, fine, centre, hist, math.radians(4.0))
    assert np.allclose(poses["argmax"][0], cand[0, 4, 1, 5])
    assert np.allclose(poses["argmax"][2], centre[2])
    assert poses["yaw median"][0, 2] == pytest.approx(cand[0, 4, 0, 0, 2], abs=math.radians(0.75) + 1e-9)
    assert poses["yaw median"][1, 2] == pytest.approx(centre[1, 2], abs=1e-9)  # flat: the middle
    assert np.allclose(poses["hist mean"][:, 2], 0.0)  # a uniform histogram over a symmetric range
    assert stats["argmax at the centre %"] == pytest.approx(100 / 3)
    assert stats["uniform entropy"] == pytest.approx(math.log(DS))
    assert stats["yaw max prob (median)"] == pytest.approx(1.0)


def test_the_correction_fit_is_one_for_the_truth_and_zero_for_the_prior(probe) -> None:
    rng = np.random.default_rng(0)
    truth = rng.uniform(-0.03, 0.03, 64)
    assert probe.correction_fit(truth, truth) == pytest.approx((1.0, 1.0))
    assert probe.correction_fit(np.zeros(64), truth) == pytest.approx((0.0, 0.0))
    slope, corr = probe.correction_fit(0.5 * truth, truth)
    assert slope == pytest.approx(0.5) and corr == pytest.approx(1.0)


def test_the_report_names_every_read_out_and_the_prior(probe) -> None:
    n = 4
    rng = np.random.default_rng(1)
    gt = rng.uniform(-1, 1, (n, 3)) * np.array([1.0, 1.0, math.radians(2)])
    cand = window(n, np.zeros((n, 3)))
    post = rng.random((n, DS, HS, HS))
    post /= post.reshape(n, -1).sum(-1).reshape(n, 1, 1, 1)
    arrays = {
        "gt": gt,
        "candidates": cand,
        "posterior": post,
        "pose_fine": (post[..., None] * cand).reshape(n, -1, 3).sum(1),
        "pose_coarse": np.zeros((n, 3)),
        "hist_yaw": np.full((n, 9), 1 / 9),
        "cost": rng.random((n, DS, HS, HS)),
        "yaw_range_rad": math.radians(4.0),
        "sweep": np.abs(np.arange(13) - 6.0)[None].repeat(n, 0),  # minimum at the truth, every frame
    }
    text = probe.report("toy", arrays)
    for label in ("prior", "coarse", "fine", "argmax", "yaw median", "hist mean", "D_fused spread"):
        assert label in text
    assert "argmin at the truth in 100 %" in text
    prior_row = next(line for line in text.splitlines() if line.startswith("| prior"))
    lat = float(prior_row.split("|")[2])
    assert lat == pytest.approx(np.abs(gt[:, 1]).mean(), abs=1e-3)


def test_the_true_position_sweep_finds_the_true_yaw_in_perfect_features(tiny_run_config) -> None:
    """Visual features that are the map's at the true pose: eq. 12's cost over the true yaw ± 3° must be
    lowest at the truth (a sweep that missed it would call informative features blind)."""
    probe = load_benchmark("registration_probe")
    torch.manual_seed(0)
    config = {**tiny_run_config()["model"]["config"], "in_channels": 4, "map_resolution_m": 1.0}
    model = UViLAR(UViLARConfig.from_dict(config)).eval()
    b, d, hm = 3, 8, 40
    fm = F.normalize(F.avg_pool2d(torch.randn(b, d, hm + 4, hm + 4), 5, 1), dim=1)  # smooth, 1 m cells
    gt = torch.tensor([[0.6, -0.4, math.radians(1.2)], [-1.0, 0.3, math.radians(-2.0)], [0.0, 0.0, 0.0]])
    res = torch.ones(b)
    pts = se2_apply(gt.view(b, 1, 1, 3), model.vis_points.view(1, 1, -1, 2))
    fv = sample_crop(fm, pts, res)[:, :, 0].reshape(b, d, model.hv, model.wv)
    o = {
        "fv": fv,
        "fm": fm,
        "visible": torch.ones(b, model.hv, model.wv, dtype=torch.bool),
        "map_valid_bev": torch.ones(b, hm, hm),
    }
    with torch.no_grad():
        sweep = probe.true_position_sweep(model, o, gt, res).numpy()
    assert sweep.shape == (b, len(probe.SWEEP_DEG))
    assert (sweep.argmin(-1) == len(probe.SWEEP_DEG) // 2).all()


def test_the_baseline_counterpart_counts_the_frames_at_the_nearest_rotation(probe) -> None:
    err = np.radians(np.array([0.2, -0.5, 0.9, -1.0, 2.5]))
    text = probe.report("bl", {"baseline_error": err, "rotation_step_rad": math.radians(1.0)})
    assert "within ±0.5° of the true yaw (the nearest rotation) in 40 %" in text
    assert "within ±1.0° in 80 %" in text
    assert f"mean |error| {np.degrees(np.abs(err)).mean():.2f}°" in text


@pytest.mark.parametrize("sign, dead", [(-1.0, 100.0), (1.0, 0.0)])
def test_dead_association_rows_are_the_rows_whose_relu_passes_nothing(
    tiny_run_config, sign: float, dead: float
) -> None:
    """Eq. 4 as written on large anti-aligned features: every pre-activation of eq. 5 is below 0 and P is
    exactly uniform (the paper-literal variant's collapse); aligned features keep every row alive."""
    probe = load_benchmark("registration_probe")
    config = {**tiny_run_config()["model"]["config"], "in_channels": 4, "map_resolution_m": 1.0}
    model = UViLAR(UViLARConfig.from_dict({**config, "ga_scaled_dot": False, "bev_resolution_m": 1.0})).eval()
    assert model.stride == 1 and model.ga.mix is not None
    b, d, hm = 2, 8, 12
    base = F.normalize(torch.rand(b, d, 1, 1) + 0.5, dim=1) * 10.0  # one direction, |f| = 10
    fm = base.expand(b, d, hm, hm) + 0.01 * torch.randn(b, d, hm, hm)
    fv = sign * base.expand(b, d, model.hv, model.wv)
    o = {
        "fv": fv,
        "fm": fm,
        "visible": torch.ones(b, model.hv, model.wv, dtype=torch.bool),
        "map_valid_bev": torch.ones(b, hm, hm),
        "uncertainty_field": torch.zeros(b, 1, model.hv, model.wv),
    }
    with torch.no_grad():
        rows = probe.dead_association_rows(model, o)
        _, log_p = model.ga(fv, fm, o["uncertainty_field"], o["map_valid_bev"].flatten(1).bool())
    assert rows.shape == (b * model.hv * model.wv,)
    assert 100.0 * rows.mean() == pytest.approx(dead)
    if dead:  # what "dead" means: the association is exactly uniform
        assert torch.allclose(log_p, torch.full_like(log_p, -math.log(hm * hm)))
