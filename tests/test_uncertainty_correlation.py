"""The σ–error rank correlation the demo report and the accuracy benchmark print."""

from __future__ import annotations

import math

import numpy as np

from uvilar.metrics import uncertainty_correlation


def rows(lat: np.ndarray, lon: np.ndarray, sigma: np.ndarray, heading: float, delta: float) -> list[dict]:
    """Frames with the truth at the origin heading ``heading`` and the prior ``delta`` off it."""
    c, s = math.cos(heading), math.sin(heading)
    out = []
    for a, b, sg in zip(lat, lon, sigma, strict=True):
        pose = [c * b - s * a, s * b + c * a, heading + 0.001]
        out.append(
            {
                "pose_world": pose,
                "gt_pose_world": [0.0, 0.0, heading],
                "sigma": list(sg),
                "gt_pose_in_crop": [0.0, 0.0, delta],
            }
        )
    return out


def test_each_axis_is_ranked_against_its_own_sigma() -> None:
    rng = np.random.default_rng(0)
    n = 40
    lat, lon = rng.uniform(0.01, 2, n), rng.uniform(0.01, 2, n)
    # σ_y (crop left axis) follows the lateral error, σ_x the longitudinal one
    sigma = np.stack([lon * 0.5 + 0.1, lat * 0.5 + 0.1, rng.uniform(0.01, 0.02, n)], 1)
    corr = uncertainty_correlation(rows(lat, lon, sigma, heading=0.7, delta=0.0))
    assert corr["lateral"] > 0.99 and corr["longitudinal"] > 0.99
    # the crop axes 90° off the true heading: σ_x now measures the lateral direction
    swapped = uncertainty_correlation(rows(lat, lon, sigma[:, [1, 0, 2]], heading=0.7, delta=math.pi / 2))
    assert swapped["lateral"] > 0.99 and swapped["longitudinal"] > 0.99
    # unrelated σ: no correlation to speak of; constant σ: NaN
    random_sigma = np.stack([rng.uniform(0.1, 1, n)] * 3, 1)
    assert abs(uncertainty_correlation(rows(lat, lon, random_sigma, 0.7, 0.0))["lateral"]) < 0.4
    assert math.isnan(uncertainty_correlation(rows(lat, lon, np.ones((n, 3)), 0.7, 0.0))["position"])


def test_calibration_of_gaussian_errors_with_their_true_sigma() -> None:
    from uvilar.metrics import uncertainty_calibration

    rng = np.random.default_rng(1)
    n = 4000
    sd = rng.uniform(0.2, 2.0, n)
    lat, lon = rng.normal(0, sd), rng.normal(0, 2 * sd)
    sigma = np.stack([2 * sd, sd, np.full(n, 0.01)], 1)  # σx along the heading (longitudinal), σy lateral
    cal = uncertainty_calibration(rows(lat, lon, sigma, heading=0.3, delta=0.0))
    for dof in ("lateral", "longitudinal"):
        assert abs(cal[f"{dof}@1σ"] - 0.683) < 0.03 and abs(cal[f"{dof}@2σ"] - 0.954) < 0.02
    # an overconfident σ (half the truth) covers far less
    over = uncertainty_calibration(rows(lat, lon, sigma / 2, heading=0.3, delta=0.0))
    assert over["lateral@1σ"] < 0.45
