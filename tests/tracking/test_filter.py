"""The SE(2) EKF on synthetic drives with known noise: convergence, consistency, gating, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uvilar.errors import UvilarError
from uvilar.geometry import compose, wrap_angle
from uvilar.tracking.filter import (
    MotionNoise,
    SE2Filter,
    chi2_quantile,
    measurement_covariance,
    nees,
    nees_bounds,
)

MOTION = MotionNoise()
R_SIGMA = np.array([0.4, 0.4, math.radians(0.8)])  # measurement σ (world axes for these tests)


def _drive(kind: str, n: int = 60, dt: float = 1.0) -> np.ndarray:
    """True per-step motion [n, 3] (dx, dy, dyaw): 8 m/s straight, or a constant-radius curve."""
    yaw_rate = 0.0 if kind == "straight" else math.radians(6.0)
    dyaw = yaw_rate * dt
    chord = 8.0 * dt * (np.sinc(dyaw / 2 / math.pi))
    return np.tile([chord * math.cos(dyaw / 2), chord * math.sin(dyaw / 2), dyaw], (n, 1))


def _run(
    kind: str, seed: int, start_error: tuple[float, float, float] = (3.0, -2.0, math.radians(3.0)), n: int = 60
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Truth, filter estimates and covariances along a drive with odometry and pose noise drawn from
    exactly the covariances the filter assumes."""
    rng = np.random.default_rng(seed)
    truth = np.array([100.0, 50.0, 0.3])
    p0 = np.diag([2.0**2, 2.0**2, math.radians(2.0) ** 2])
    f = SE2Filter(truth + np.asarray(start_error), p0, MOTION, gate_p=None)
    truths, ests, covs = [], [], []
    for u in _drive(kind, n):
        truth = compose(truth, u)
        q = MOTION.covariance(u, 1.0)
        f.predict(np.r_[u + rng.multivariate_normal(np.zeros(3), q), 1.0])
        z = truth + rng.normal(0.0, R_SIGMA)
        f.update(z, np.diag(R_SIGMA**2))
        truths.append(truth.copy())
        ests.append(f.x.copy())
        covs.append(f.p.copy())
    return np.array(truths), np.array(ests), covs


@pytest.mark.parametrize("kind", ["straight", "curved"])
def test_the_filter_converges_from_a_wrong_start_to_better_than_its_measurements(kind: str) -> None:
    truth, est, _ = _run(kind, seed=1)
    pos_err = np.hypot(*(est[:, :2] - truth[:, :2]).T)
    yaw_err = np.abs(wrap_angle(est[:, 2] - truth[:, 2]))
    assert pos_err[0] < 1.5, "the first measurement pulls the start (3.6 m off) in"
    # converged: below the per-frame measurement error (σ 0.4 m per axis → mean |e| ≈ 0.5 m)
    assert pos_err[20:].mean() < 0.35 and np.degrees(yaw_err[20:]).mean() < 0.5


def test_nees_of_a_consistent_estimator_lies_inside_its_chi2_bounds() -> None:
    """Monte Carlo over 40 drives whose start error is drawn from P0: at each checked step the mean
    NEES over the drives (independent) lies in the χ²(3·40)/40 interval; an over-confident filter
    (P scaled down 4×) falls outside it."""
    runs, steps = 40, (5, 15, 29)
    p0_sd = np.array([2.0, 2.0, math.radians(2.0)])
    per_step: dict[int, list[float]] = {k: [] for k in steps}
    for seed in range(runs):
        start = np.random.default_rng(1000 + seed).normal(0.0, p0_sd)
        truth, est, covs = _run("curved", seed=100 + seed, start_error=tuple(start), n=30)
        for k in steps:
            d = truth[k] - est[k]
            d[2] = wrap_angle(d[2])
            per_step[k].append(nees(d, covs[k]))
    lo, hi = nees_bounds(runs)
    for k in steps:
        mean = float(np.mean(per_step[k]))
        assert lo < mean < hi, (k, mean, lo, hi)
        assert mean * 4 > hi


def test_a_gated_outlier_does_not_move_the_estimate() -> None:
    f = SE2Filter([0.0, 0.0, 0.0], np.diag([0.3**2, 0.3**2, math.radians(1.0) ** 2]), gate_p=0.999)
    before_x, before_p = f.x.copy(), f.p.copy()
    res = f.update([25.0, -10.0, 0.0], np.diag([0.5**2, 0.5**2, math.radians(1.0) ** 2]))
    assert not res.accepted and res.mahalanobis2 > chi2_quantile(0.999, 3) and f.rejected == 1
    assert np.array_equal(f.x, before_x) and np.array_equal(f.p, before_p)
    ok = f.update([0.2, -0.1, 0.0], np.diag([0.5**2, 0.5**2, math.radians(1.0) ** 2]))
    assert ok.accepted and 0 < f.x[0] < 0.2


def test_the_filter_is_deterministic_and_keeps_its_covariance_positive_definite() -> None:
    a = _run("curved", seed=7)
    b = _run("curved", seed=7)
    assert np.array_equal(a[1], b[1])
    for p in a[2]:
        assert np.allclose(p, p.T) and np.linalg.eigvalsh(p).min() > 0


def test_measurement_sigma_is_rotated_from_the_crop_frame_into_the_world() -> None:
    r = measurement_covariance([2.0, 0.5, 0.01], math.pi / 2)  # crop heading north: its x is world y
    assert r[1, 1] == pytest.approx(4.0) and r[0, 0] == pytest.approx(0.25) and r[2, 2] == pytest.approx(1e-4)


def test_chi2_quantiles_match_the_table() -> None:
    assert chi2_quantile(0.95, 3) == pytest.approx(7.815, rel=1e-3)
    assert chi2_quantile(0.999, 3) == pytest.approx(16.266, rel=1e-3)
    assert chi2_quantile(0.025, 300) == pytest.approx(253.9, rel=1e-3)


@pytest.mark.parametrize("sigma", [[float("nan"), 1.0, 0.01], [1.0, -1.0, 0.01], [1.0, 1.0, float("inf")]])
def test_nan_or_negative_sigma_is_a_clear_error(sigma: list[float]) -> None:
    with pytest.raises(UvilarError, match="σ"):
        measurement_covariance(sigma, 0.0)


@pytest.mark.parametrize("odo", [[1.0, 0.0, 0.0, 0.0], [1.0, float("nan"), 0.0, 1.0], [1.0, 0.0, 0.0]])
def test_bad_odometry_is_a_clear_error(odo: list[float]) -> None:
    f = SE2Filter([0.0, 0.0, 0.0], np.eye(3))
    with pytest.raises(UvilarError, match="odometry"):
        f.predict(odo)
    with pytest.raises(UvilarError, match="positive definite"):
        SE2Filter([0.0, 0.0, 0.0], np.zeros((3, 3)))


def test_drives_must_have_increasing_timestamps() -> None:
    from types import SimpleNamespace

    from uvilar.tracking.run import drives_of

    def s(seq: str, t: float, fid: str) -> SimpleNamespace:
        return SimpleNamespace(frame=SimpleNamespace(sequence=seq, timestamp_s=t, frame_id=fid))

    ok = [s("b", 2.0, "b2"), s("a", 1.0, "a1"), s("b", 1.0, "b1"), s("a", 0.5, "a0")]
    assert drives_of(ok) == {"a": [3, 1], "b": [2, 0]}
    with pytest.raises(UvilarError, match="tracking needs increasing timestamps"):
        drives_of([s("a", 1.0, "a1"), s("a", 1.0, "a2")])


def test_track_config_refuses_bad_settings() -> None:
    from uvilar.tracking.run import TrackConfig

    assert TrackConfig(sigma_scale=(0.3, 0.3, 1.2)).to_dict()["sigma_scale"] == [0.3, 0.3, 1.2]
    for bad in (
        {"mode": "kalman"},
        {"loop": "half"},
        {"fixed_sigma": (1.0, 0.0, 0.01)},
        {"sigma_scale": (1.0, -1.0, 1.0)},
        {"gate_p": 1.5},
    ):
        with pytest.raises(UvilarError):
            TrackConfig(**bad)  # type: ignore[arg-type]
